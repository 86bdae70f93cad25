# stationary at 30K (3 seeds), game_mbcd, under the quick replay's per-block, calibrated detector (issue 32; rank 45): per_block, calibration full, a reference value of 5 on "new" and 2 on the known hypotheses, clip 10, shared_block 1; figures in docs/RESULTS.md ("Detection").
name: stationary_per_block_full
scenario: stationary
algorithms: [game_mbcd]
seeds: 3
steps: 30000
overrides:
  quick:
    cusum: {new_shift: per_block, calibration: full, new_cost: 5.0, recall_cost: 2.0, llr_clip: 10.0, shared_block: 1.0, disagreement_gate: 1.0}

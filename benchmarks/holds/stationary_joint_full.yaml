# stationary at 30K (3 seeds), game_mbcd, under the detector the quick replay ranks third (issue 32; rank 3, its first with the joint "new"): joint, calibration full, a reference value of 2 on the known hypotheses, clip 10, shared_block 1; figures in docs/RESULTS.md ("Detection").
name: stationary_joint_full
scenario: stationary
algorithms: [game_mbcd]
seeds: 3
steps: 30000
overrides:
  quick:
    cusum: {new_shift: joint, calibration: full, new_cost: 0.0, recall_cost: 2.0, llr_clip: 10.0, shared_block: 1.0, disagreement_gate: 1.0}

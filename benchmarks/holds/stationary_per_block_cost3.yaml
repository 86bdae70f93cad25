# stationary at 30K (3 seeds), [game_mbcd, mbcd] under per_block, calibration off, new_cost 3, recall_cost 0, clip 10, shared_block 2, gate 1, delta 2 (issue 32: the replay's rank 75, the baseline of the closed-loop variants); figures in docs/RESULTS.md ("Detection").
name: stationary_per_block_cost3
scenario: stationary
algorithms: [game_mbcd, mbcd]
seeds: 3
steps: 30000
overrides:
  quick:
    cusum: {new_shift: per_block, calibration: "off", new_cost: 3.0, recall_cost: 0.0, llr_clip: 10.0, shared_block: 2.0, disagreement_gate: 1.0, delta: 2.0}

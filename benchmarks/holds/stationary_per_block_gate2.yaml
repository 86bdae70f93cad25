# stationary at 30K (3 seeds), game_mbcd, under the replay's first once the gate and delta vary (issue 32; rank 1 of the replay over gate and delta): per_block, calibration off, new_cost 12, recall_cost 5, clip 10, shared_block 1, gate 2, delta 1.5; figures in docs/RESULTS.md ("Detection").
name: stationary_per_block_gate2
scenario: stationary
algorithms: [game_mbcd]
seeds: 3
steps: 30000
overrides:
  quick:
    cusum: {new_shift: per_block, calibration: "off", new_cost: 12.0, recall_cost: 5.0, llr_clip: 10.0, shared_block: 1.0, disagreement_gate: 2.0, delta: 1.5}

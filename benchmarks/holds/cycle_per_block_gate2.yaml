# cycle at 60K, game_mbcd, the replay's first once the gate and delta vary (issue 32; rank 1 of the replay over gate and delta: 72% of the changes right, no false alarm on the 24 runs): per_block, calibration off, new_cost 12, recall_cost 5, clip 10, shared_block 1, gate 2, delta 1.5.
name: cycle_per_block_gate2
scenario: cycle
algorithms: [game_mbcd]
seeds: 4
steps: 60000
overrides:
  quick:
    cusum: {new_shift: per_block, calibration: "off", new_cost: 12.0, recall_cost: 5.0, llr_clip: 10.0, shared_block: 1.0, disagreement_gate: 2.0, delta: 1.5}

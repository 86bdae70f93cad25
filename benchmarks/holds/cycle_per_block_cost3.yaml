# cycle at 60K, game_mbcd, under per_block, calibration off, new_cost 3, recall_cost 0, clip 10, shared_block 2, gate 1, delta 2 (issue 32's baseline for the variants beside it: the replay's rank 75).
name: cycle_per_block_cost3
scenario: cycle
algorithms: [game_mbcd]
seeds: 4
steps: 60000
overrides:
  quick:
    cusum: {new_shift: per_block, calibration: "off", new_cost: 3.0, recall_cost: 0.0, llr_clip: 10.0, shared_block: 2.0, disagreement_gate: 1.0, delta: 2.0}

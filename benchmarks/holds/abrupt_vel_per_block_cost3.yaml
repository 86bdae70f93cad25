# abrupt_vel at 60K (2 seeds, as a quick study), [mbcd, game_mbcd] under per_block, calibration off, new_cost 3, recall_cost 0, clip 10, shared_block 2, gate 1, delta 2 (issue 32: the replay's rank 75, the quick preset's detector, pinned); figures in docs/RESULTS.md ("Detection").
name: abrupt_vel_per_block_cost3
scenario: abrupt_vel
algorithms: [mbcd, game_mbcd]
seeds: 2
steps: 60000
overrides:
  quick:
    cusum: {new_shift: per_block, calibration: "off", new_cost: 3.0, recall_cost: 0.0, llr_clip: 10.0, shared_block: 2.0, disagreement_gate: 1.0, delta: 2.0}

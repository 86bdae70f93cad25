# stationary at 30K (3 seeds), game_mbcd, under the gate replay's joint, calibrated variant (issue 32; rank 8 of the replay over gate and delta): joint, calibration full, new_cost 5, recall_cost 5, clip 10, shared_block 1, gate 1.5; figures in docs/RESULTS.md ("Detection").
name: stationary_joint_full_gate15
scenario: stationary
algorithms: [game_mbcd]
seeds: 3
steps: 30000
overrides:
  quick:
    cusum: {new_shift: joint, calibration: full, new_cost: 5.0, recall_cost: 5.0, llr_clip: 10.0, shared_block: 1.0, disagreement_gate: 1.5}

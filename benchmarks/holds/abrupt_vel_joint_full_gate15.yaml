# abrupt_vel at 60K (2 seeds, as a quick study), [mbcd, game_mbcd] under the gate replay's joint, calibrated variant (issue 32; rank 8 of the replay over gate and delta): joint, calibration full, new_cost 5, recall_cost 5, clip 10, shared_block 1, gate 1.5; figures in docs/RESULTS.md ("Detection").
name: abrupt_vel_joint_full_gate15
scenario: abrupt_vel
algorithms: [mbcd, game_mbcd]
seeds: 2
steps: 60000
overrides:
  quick:
    cusum: {new_shift: joint, calibration: full, new_cost: 5.0, recall_cost: 5.0, llr_clip: 10.0, shared_block: 1.0, disagreement_gate: 1.5}

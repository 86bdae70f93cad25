# cycle at 60K, game_mbcd, the detector the quick replay ranks third (issue 32; rank 3, its first with the joint "new"): joint, calibration full, a reference value of 2 on the known hypotheses, clip 10, shared_block 1.
name: cycle_joint_full
scenario: cycle
algorithms: [game_mbcd]
seeds: 4
steps: 60000
overrides:
  quick:
    cusum: {new_shift: joint, calibration: full, new_cost: 0.0, recall_cost: 2.0, llr_clip: 10.0, shared_block: 1.0, disagreement_gate: 1.0}

# abrupt_vel (1.5 -> 3 m/s at 30K, a change of the reward alone) at the thesis preset, game_mbcd, 2 seeds, host physics, under the joint "new" with the hold's clip on recalls only (recall_cost 2, llr_clip 10, clip_scope recalls, shared_block 1: the hold, whose clip also bounds "new" and so blinds mbcd to this jump on 6 of 8 seeds, and the margin without a clip, whose recalls do not hold on 4 of 8; the preset's other values; issue 32, benchmarks/holds/detector_thesis_closed.tsv).
name: thesis_abrupt_vel_joint_recall_clip
scenario: abrupt_vel
algorithms: [game_mbcd]
seeds: 2
steps: 60000
overrides:
  thesis: {env: {physics: mujoco_c}, cusum: {new_shift: joint, recall_cost: 2.0, llr_clip: 10.0, clip_scope: recalls, shared_block: 1.0}}

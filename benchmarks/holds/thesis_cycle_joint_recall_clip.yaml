# cycle at 60K (contexts of 7,500 steps, as the quick closed loops) at the thesis preset, game_mbcd, 2 seeds, host physics, under the joint "new" with the hold's clip on recalls only (recall_cost 2, llr_clip 10, clip_scope recalls, shared_block 1: the hold, whose clip also bounds "new" and so blinds mbcd to the reward's jump on 6 of 8 abrupt_vel seeds, and the margin without a clip, whose recalls do not hold there on 4 of 8; the preset's other values; issue 32, benchmarks/holds/detector_thesis_closed.tsv).
name: thesis_cycle_joint_recall_clip
scenario: cycle
algorithms: [game_mbcd]
seeds: 2
steps: 60000
overrides:
  thesis: {env: {physics: mujoco_c}, cusum: {new_shift: joint, recall_cost: 2.0, llr_clip: 10.0, clip_scope: recalls, shared_block: 1.0}}

# abrupt_vel (1.5 -> 3 m/s at 30K, a change of the reward alone) at the thesis preset, game_mbcd, 2 seeds, host physics, under the joint "new" with a margin on recalls (recall_cost 2, shared_block 1, no clip: the hold without its llr_clip, which blinds mbcd's joint "new" to this jump on 6 of 8 seeds; the preset's other values; issue 32, benchmarks/holds/detector_thesis_closed.tsv).
name: thesis_abrupt_vel_joint_margin
scenario: abrupt_vel
algorithms: [game_mbcd]
seeds: 2
steps: 60000
overrides:
  thesis: {env: {physics: mujoco_c}, cusum: {new_shift: joint, recall_cost: 2.0, shared_block: 1.0}}

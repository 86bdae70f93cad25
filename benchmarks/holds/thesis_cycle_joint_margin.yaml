# cycle at 60K (contexts of 7,500 steps, as the quick closed loops) at the thesis preset, game_mbcd, 2 seeds, host physics, under the joint "new" with a margin on recalls (recall_cost 2, shared_block 1, no clip: the hold without its llr_clip, which the thesis replay finds as prompt as the public code's statistic with 1 false alarm on 8 runs against 25; the preset's other values; issue 32, benchmarks/holds/detector_thesis_closed.tsv).
name: thesis_cycle_joint_margin
scenario: cycle
algorithms: [game_mbcd]
seeds: 2
steps: 60000
overrides:
  thesis: {env: {physics: mujoco_c}, cusum: {new_shift: joint, recall_cost: 2.0, shared_block: 1.0}}

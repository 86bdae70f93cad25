# cycle at 60K (contexts of 7,500 steps, as the quick closed loops) at the thesis preset, game_mbcd, 2 seeds, host physics, under the joint "new" with a hold on recalls (recall_cost 2, llr_clip 10, shared_block 1: the thesis replay's false-alarm-free first; the preset's other values; issue 32, benchmarks/holds/detector_thesis_closed.tsv).
name: thesis_cycle_joint_hold
scenario: cycle
algorithms: [game_mbcd]
seeds: 2
steps: 60000
overrides:
  thesis: {env: {physics: mujoco_c}, cusum: {new_shift: joint, recall_cost: 2.0, llr_clip: 10.0, shared_block: 1.0}}

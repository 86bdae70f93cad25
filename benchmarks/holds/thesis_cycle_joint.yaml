# cycle at 60K (contexts of 7,500 steps, as the quick closed loops) at the thesis preset, game_mbcd, 2 seeds, host physics, under the thesis preset's detector (the public code's statistic, the joint "new"; issue 32, benchmarks/holds/detector_thesis_closed.tsv).
name: thesis_cycle_joint
scenario: cycle
algorithms: [game_mbcd]
seeds: 2
steps: 60000
overrides:
  thesis: {env: {physics: mujoco_c}, cusum: {new_shift: joint}}

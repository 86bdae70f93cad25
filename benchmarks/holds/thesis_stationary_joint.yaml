# stationary at 30K (false alarms) at the thesis preset, game_mbcd, 2 seeds, host physics, under the thesis preset's detector (the public code's statistic, the joint "new"; issue 32, benchmarks/holds/detector_thesis_closed.tsv).
name: thesis_stationary_joint
scenario: stationary
algorithms: [game_mbcd]
seeds: 2
steps: 30000
overrides:
  thesis: {env: {physics: mujoco_c}, cusum: {new_shift: joint}}

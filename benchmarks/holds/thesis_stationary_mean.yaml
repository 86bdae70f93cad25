# stationary at 30K at the thesis preset, game_mbcd, 2 seeds, host physics, under a mean-shift "new" (cusum.new_mode mean, new_tau 50, new_cost 0.5: the separation benchmark's choice on the thesis models, false-alarm-free on held-out uniform and smoothed policies; the preset's other values; issue 32, docs/RESULTS.md "Detection").
name: thesis_stationary_mean
scenario: stationary
algorithms: [game_mbcd]
seeds: 2
steps: 30000
overrides:
  thesis: {env: {physics: mujoco_c}, cusum: {new_shift: joint, new_mode: mean, new_tau: 50.0, new_cost: 0.5}}

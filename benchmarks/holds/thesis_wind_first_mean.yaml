# healthy, the leg failure, then the -4 N wind on top of the leg failure (the third context keeps leg_factor 0, unlike cycle's third; 7,000 steps each: the leg's and the wind's first visits) at the thesis preset, game_mbcd, 2 seeds, host physics, under a mean-shift "new" (cusum.new_mode mean, new_tau 50, new_cost 0.5; the preset's other values; issue 32, docs/RESULTS.md "Detection"): the wind's first visit in 21K steps (episodes of 1000 steps at the thesis preset), for a short GPU hold.
name: thesis_wind_first_mean
contexts:
  - {type: stationary, duration: 7000}
  - {type: stationary, duration: 7000, leg_factor: 0.0}
  - {type: stationary, duration: 7000, wind: -4.0}
algorithms: [game_mbcd]
seeds: 2
steps: 21000
overrides:
  thesis: {env: {physics: mujoco_c}, cusum: {new_shift: joint, new_mode: mean, new_tau: 50.0, new_cost: 0.5}}

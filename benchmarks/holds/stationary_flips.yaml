# stationary at 30K, game_mbcd, 2 seeds, quick preset, on a hair trigger (the public code's statistic at h = 10): false alarms that flip between contexts, so switches come within n_drop steps of entering a context, the case the library's n_drop cap changes (docs/RESULTS.md "Detection").
name: stationary_flips
scenario: stationary
algorithms: [game_mbcd]
seeds: 2
steps: 30000
overrides:
  quick:
    cusum: {h: 10.0, new_shift: joint, calibration: "off", new_cost: 0.0, recall_cost: 0.0, llr_clip: 0.0, shared_block: 0.0}

# cycle at 60K, game_mbcd, 2 seeds, at the quick preset under the public code's statistic (joint, calibration off, no cost, clip or shared block; the quick gate 1 and floor): no switch comes less than 100 steps after the one before, so the library's n_drop cap changes nothing (the same runs to the last digit; docs/RESULTS.md "Detection").
name: cycle_public
scenario: cycle
algorithms: [game_mbcd]
seeds: 2
steps: 60000
overrides:
  quick:
    cusum: {new_shift: joint, calibration: "off", new_cost: 0.0, recall_cost: 0.0, llr_clip: 0.0, shared_block: 0.0}

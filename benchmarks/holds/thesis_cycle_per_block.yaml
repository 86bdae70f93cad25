# cycle at 60K (contexts of 7,500 steps, as the quick closed loops) at the thesis preset, game_mbcd, 2 seeds, host physics, under the per-block "new" (per_block, calibration off, no cost, clip or shared block, gate 0.5, floor 1e-8; issue 32, benchmarks/holds/detector_thesis_closed.tsv).
name: thesis_cycle_per_block
scenario: cycle
algorithms: [game_mbcd]
seeds: 2
steps: 60000
overrides:
  thesis: {env: {physics: mujoco_c}, cusum: {new_shift: per_block}}

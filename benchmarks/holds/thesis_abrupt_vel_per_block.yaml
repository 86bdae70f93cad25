# abrupt_vel (1.5 -> 3 m/s at 30K, a change of the reward alone) at the thesis preset, game_mbcd, 2 seeds, host physics, under the per-block "new" (per_block, calibration off, no cost, clip or shared block, gate 0.5, floor 1e-8; issue 32, benchmarks/holds/detector_thesis_closed.tsv).
name: thesis_abrupt_vel_per_block
scenario: abrupt_vel
algorithms: [game_mbcd]
seeds: 2
steps: 60000
overrides:
  thesis: {env: {physics: mujoco_c}, cusum: {new_shift: per_block}}

# stationary at 30K (false alarms) at the thesis preset, game_mbcd, 2 seeds, host physics, under the thesis preset's detector with the disagreement gate lifted (min_steps kept; issue 32, benchmarks/holds/detector_thesis_closed.tsv phase 5).
name: thesis_stationary_gate_off
scenario: stationary
algorithms: [game_mbcd]
seeds: 2
steps: 30000
overrides:
  thesis: {env: {physics: mujoco_c}, cusum: {new_shift: joint, disagreement_gate: 1.0e+6}}

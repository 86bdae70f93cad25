# stationary at 30K (false alarms) in the closed loop on the CPU: the quick preset with the thesis's model sizes (as wind_first_thesis_models), game_mbcd, 2 seeds, under the thesis preset's detector with the disagreement gate lifted (min_steps kept; issue 32, docs/RESULTS.md "Detection": does the gate hold off false alarms?).
name: stationary_thesis_models_gate_off
scenario: stationary
algorithms: [game_mbcd]
seeds: 2
steps: 30000
overrides:
  quick:
    model: {n_members: 5, hidden: [200, 200, 200, 200]}
    fit: {max_epochs: 100, max_holdout: 5000}
    cusum: {new_shift: joint, new_mode: std, new_cost: 0.0, disagreement_gate: 1.0e+6, density_floor: 1.0e-8, llr_clip: 0.0, shared_block: 0.0}

# healthy, the leg failure, then the -4 N wind on top of it (7,000 steps each, as thesis_wind_first_joint) in the closed loop on the CPU: the quick preset with the thesis's model sizes (5 members of 4 x 200, fit to 100 epochs, holdout 5000), game_mbcd, 2 seeds, under the thesis preset's detector (the public code's: joint larger-variance "new", delta 2, no cost, gate 0.5, floor 1e-8, no clip or shared block); `benchmarks.closed_trace ... --set cusum.disagreement_gate=1e6` lifts the gate (issue 32, docs/RESULTS.md "Detection": does the gate's closing at the wind hide it?).
name: wind_first_thesis_models
contexts:
  - {type: stationary, duration: 7000}
  - {type: stationary, duration: 7000, leg_factor: 0.0}
  - {type: stationary, duration: 7000, wind: -4.0}
algorithms: [game_mbcd]
seeds: 2
steps: 21000
overrides:
  quick:
    model: {n_members: 5, hidden: [200, 200, 200, 200]}
    fit: {max_epochs: 100, max_holdout: 5000}
    cusum: {new_shift: joint, new_mode: std, new_cost: 0.0, disagreement_gate: 0.5, density_floor: 1.0e-8, llr_clip: 0.0, shared_block: 0.0}

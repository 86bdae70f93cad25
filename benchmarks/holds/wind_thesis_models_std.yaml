# The wind's first visit in the closed loop on the CPU: healthy 15K steps, then the -4 N wind 5K; the quick preset with the thesis's model sizes (5 members of 4 x 200, fit to 100 epochs, holdout 5000), game_mbcd, 2 seeds, under the public code's larger-variance "new" (std, delta 2, no cost), gate 1.0, floor 1e-8, no clip or shared block (issue 32, docs/RESULTS.md "Detection"; about 15 minutes on 2 CPU cores).
name: wind_thesis_models_std
contexts:
  - {type: stationary, duration: 15000}
  - {type: stationary, duration: 5000, wind: -4.0}
algorithms: [game_mbcd]
seeds: 2
steps: 20000
overrides:
  quick:
    model: {n_members: 5, hidden: [200, 200, 200, 200]}
    fit: {max_epochs: 100, max_holdout: 5000}
    cusum: {new_shift: joint, new_mode: std, new_cost: 0.0, disagreement_gate: 1.0, density_floor: 1.0e-8, llr_clip: 0.0, shared_block: 0.0}

# abrupt_leg at 60K (2 seeds, as the quick study), [mbcd] under the gate replay's first (issue 32): per_block, calibration off, new_cost 12, recall_cost 5, clip 10, shared_block 1, gate 2, delta 1.5; figures in docs/RESULTS.md ("Detection").
name: abrupt_leg_per_block_gate2
scenario: abrupt_leg
algorithms: [mbcd]
seeds: 2
steps: 60000
overrides:
  quick:
    cusum: {new_shift: per_block, calibration: "off", new_cost: 12.0, recall_cost: 5.0, llr_clip: 10.0, shared_block: 1.0, disagreement_gate: 2.0, delta: 1.5}

# drift_leg at 60K (2 seeds, as the quick study), [mbcd] under the quick replay's first detector (issue 32; rank 1): per_block, calibration off, a reference value of 5 on "new" and 2 on the known hypotheses, clip 10, shared_block 1; figures in docs/RESULTS.md ("Detection").
name: drift_leg_per_block_off
scenario: drift_leg
algorithms: [mbcd]
seeds: 2
steps: 60000
overrides:
  quick:
    cusum: {new_shift: per_block, calibration: "off", new_cost: 5.0, recall_cost: 2.0, llr_clip: 10.0, shared_block: 1.0, disagreement_gate: 1.0}

# stationary at 30K (3 seeds), game_mbcd, the recall test's detector (issue 32; rank 74 of the three-family quick replay): per_block, calibration off, a reference value of 3 on "new" and none on the known hypotheses, clip 10, shared_block 2; against docs/RESULTS.md's stationary table (the preset's detector).
name: stationary_recall_test
scenario: stationary
algorithms: [game_mbcd]
seeds: 3
steps: 30000
overrides:
  quick:
    cusum: {new_shift: per_block, calibration: "off", new_cost: 3.0, recall_cost: 0.0, llr_clip: 10.0, shared_block: 2.0}

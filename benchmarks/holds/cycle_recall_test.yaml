# cycle at 60K, game_mbcd, the recall test's detector (issue 32; rank 74 of the three-family quick replay): per_block, calibration off, a reference value of 3 on "new" and none on the known hypotheses, clip 10, shared_block 2.
name: cycle_recall_test
scenario: cycle
algorithms: [game_mbcd]
seeds: 4
steps: 60000
overrides:
  quick:
    cusum: {new_shift: per_block, calibration: "off", new_cost: 3.0, recall_cost: 0.0, llr_clip: 10.0, shared_block: 2.0}

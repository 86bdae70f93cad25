# cycle at 60K, game_mbcd, the detector the quick replay ranks first (issue 32; rank 1, no false alarm on the 24 runs): per_block, calibration off, a reference value of 5 on "new" and 2 on the known hypotheses, clip 10, shared_block 1.
name: cycle_per_block_off
scenario: cycle
algorithms: [game_mbcd]
seeds: 4
steps: 60000
overrides:
  quick:
    cusum: {new_shift: per_block, calibration: "off", new_cost: 5.0, recall_cost: 2.0, llr_clip: 10.0, shared_block: 1.0, disagreement_gate: 1.0}

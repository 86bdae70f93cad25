# cycle at 60K, game_mbcd, the quick preset's detector (issue 32's baseline for the variants beside it).
name: cycle_default
scenario: cycle
algorithms: [game_mbcd]
seeds: 4
steps: 60000

# drift_leg with the env stepped by MuJoCo's C engine on the host (the fast physics on one GPU).
name: drift_leg
scenario: drift_leg
algorithms: [game_mbcd, mbcd, pal]
seeds: 5
steps: 60000
overrides:
  thesis: {env: {physics: mujoco_c}}
  quick: {env: {physics: mujoco_c}}
  tiny: {env: {physics: mujoco_c}}

# abrupt_vel's first 36K steps (1.5 -> 3 m/s at 30K, a change of the reward alone; 6K steps after the jump, where 2 of the margin's 4 runs with false recalls and both of the preset detector's had their first: 35.4-36.0K) at the thesis preset, mbcd, 8 seeds, host physics, under the joint "new" with the hold's clip on recalls only (recall_cost 2, llr_clip 10, clip_scope recalls, shared_block 1), in chunks of 3 episodes (one compilation; a cut hold keeps the jump's first 3K steps), for a hold too short for plan phase 14's 60K (issue 32, benchmarks/holds/detector_thesis_closed.tsv).
name: thesis_abrupt_vel_36k_joint_recall_clip
contexts:
  - {type: stationary, duration: 30000}
  - {type: stationary, duration: 6000, target_velocity: 3.0}
algorithms: [mbcd]
seeds: 8
steps: 36000
overrides:
  thesis: {chunk_episodes: 3, env: {physics: mujoco_c}, cusum: {new_shift: joint, recall_cost: 2.0, llr_clip: 10.0, clip_scope: recalls, shared_block: 1.0}}

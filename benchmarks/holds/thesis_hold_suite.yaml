# The hold on recalls at the thesis preset on cycle and abrupt_vel as one vmapped batch per algorithm (the two studies share steps and overrides; issue 32, benchmarks/holds/detector_thesis_closed.tsv phase 9: mbcd, 8 seeds, 16 runs). Paths from the repository root.
name: thesis_hold
studies: [benchmarks/holds/thesis_cycle_joint_hold.yaml, benchmarks/holds/thesis_abrupt_vel_joint_hold.yaml]

# The thesis's studies together (SPEC.md table, Figures 2-7): each algorithm runs every study of
# the same length as one vmapped batch (5 scenarios x seeds), then loglik_drift. Results go to
# results/<study>/ as for each study alone; the batches' checkpoints to results/thesis/.
name: thesis
studies: [stationary, abrupt_leg, abrupt_vel, drift_leg, drift_vel, loglik_drift]

"""CUSUM context detection and the context library (thesis §5.2, Algorithm 1)."""
from gmbcd_jax.detection.cusum import (CALIBRATIONS, CusumConfig, CusumParams, Evidence, block_gaps,
                                       calibrated_var, context_gaussians, context_log_likelihoods,
                                       cusum_decide, cusum_gate, cusum_statistics, cusum_update,
                                       ensemble_disagreement, evidence, floored,
                                       hypothesis_log_likelihoods, new_hypothesis_blocks,
                                       new_log_likelihood)
from gmbcd_jax.detection.library import (ContextSlot, DetectionEvent, Library, detect_step,
                                         library_init, live_slot, oracle_switch, record_transition,
                                         set_live_fields, set_live_slot, slot_init, switch_context)

__all__ = ["CALIBRATIONS", "CusumConfig", "CusumParams", "Evidence", "block_gaps", "calibrated_var",
           "context_gaussians", "context_log_likelihoods", "cusum_decide", "cusum_gate",
           "cusum_statistics",
           "cusum_update", "ensemble_disagreement", "evidence", "floored",
           "hypothesis_log_likelihoods", "new_hypothesis_blocks", "new_log_likelihood",
           "ContextSlot", "DetectionEvent", "Library", "detect_step", "library_init", "live_slot",
           "oracle_switch",
           "record_transition", "set_live_fields", "set_live_slot", "slot_init", "switch_context"]

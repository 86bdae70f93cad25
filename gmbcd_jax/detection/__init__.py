"""CUSUM context detection and the context library (thesis §5.2, Algorithm 1)."""
from gmbcd_jax.detection.cusum import (CusumConfig, CusumParams, context_log_likelihoods,
                                       cusum_decide, cusum_statistics, cusum_update,
                                       ensemble_disagreement, floored, new_hypothesis_log_prob,
                                       new_log_likelihood, output_log_probs)
from gmbcd_jax.detection.library import (ContextSlot, DetectionEvent, Library, detect_step,
                                         library_init, live_slot, record_transition,
                                         set_live_fields, set_live_slot, slot_init, switch_context)

__all__ = ["CusumConfig", "CusumParams", "context_log_likelihoods", "cusum_decide",
           "cusum_statistics", "cusum_update", "ensemble_disagreement", "floored", "new_hypothesis_log_prob",
           "new_log_likelihood", "output_log_probs",
           "ContextSlot", "DetectionEvent", "Library", "detect_step", "library_init", "live_slot",
           "record_transition", "set_live_fields", "set_live_slot", "slot_init", "switch_context"]

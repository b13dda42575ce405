"""Discrepancy workflow: where, and by which missing catalog effect, a profile's model power
departs from a measured flight (docs/discrepancy.md).

    from powersvc.discrepancy import FlightData, calibrate, search_effects, analyse, write_outputs
"""
from .fit import CalibrationResult, FitResult, SearchResult, calibrate, model_power_w, search_effects
from .flight import FlightData, MeasuredArrays, MeasurementNoise, synthetic_flight
from .regimes import classify, regime_stats
from .report import analyse, profile_text_with, write_outputs, write_profile

__all__ = ["FlightData", "MeasuredArrays", "MeasurementNoise", "synthetic_flight", "calibrate", "search_effects",
           "model_power_w", "classify", "regime_stats", "analyse", "write_outputs", "profile_text_with", "write_profile",
           "CalibrationResult", "FitResult", "SearchResult"]

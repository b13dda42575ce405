"""Prediction: the scenarios' forward model (predictor), one prediction as a job (job), the records (record)."""
from .job import PredictionJob, RecordContext
from .predictor import MissionPlan, Waypoint
from .record import Band, PowerRecord, Prediction, StateRecord

__all__ = ["Band", "MissionPlan", "PowerRecord", "Prediction", "PredictionJob", "RecordContext", "StateRecord",
           "Waypoint"]

"""Calibrated recognition confidence: the model, its fitting procedure and the shipped asset.

* :mod:`service.calibration.model` turns what the service knows about one face and one enrolled person
  (distance, margin to the nearest other person, estimated yaw/pitch, detector score, face size) into
  the probability that the person is right, and picks the open-set operating point from a target FAR.
* :mod:`service.calibration.fit` fits that model on labelled events (genuine / impostor / stranger).
* ``assets/confidence.json`` is the fitted model the service loads by default
  (see ``docs/results/open-set.md``).

Pure numpy: no FastAPI, ONNX or I/O besides reading and writing the asset.
"""

from service.calibration.model import (
    DEFAULT_ASSET,
    ConfidenceModel,
    FaceContext,
    load_model,
)

__all__ = ["DEFAULT_ASSET", "ConfidenceModel", "FaceContext", "load_model"]

"""Controller service: image-based visual servo and landing state machine -> VelocityCommand."""
from services.controller.core import STATES, Controller, ControllerConfig

__all__ = ["STATES", "Controller", "ControllerConfig"]

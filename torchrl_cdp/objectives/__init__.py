from .common import ContractionSettings, contraction_term, diffusion_loss
from .dbc import DBCLoss
from .edp import EDPLoss

__all__ = ["ContractionSettings", "DBCLoss", "EDPLoss", "contraction_term", "diffusion_loss"]

from .common import ContractionSettings, contraction_term, diffusion_loss
from .dbc import DBCLoss
from .edp import EDPLoss
from .idql import IDQLLoss

__all__ = ["ContractionSettings", "DBCLoss", "EDPLoss", "IDQLLoss", "contraction_term", "diffusion_loss"]

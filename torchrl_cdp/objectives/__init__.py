from ..contraction.config import ContractionConfig
from .common import contraction_loss, contraction_term, diffusion_loss
from .dbc import DBCLoss
from .edp import EDPLoss
from .idql import IDQLLoss

__all__ = ["ContractionConfig", "DBCLoss", "EDPLoss", "IDQLLoss", "contraction_loss", "contraction_term",
           "diffusion_loss"]

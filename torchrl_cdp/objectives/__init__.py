from ..contraction.config import ContractionConfig
from .common import contraction_loss, contraction_term, diffusion_loss
from .dbc import DBCLoss
from .edp import EDPLoss
from .idql import IDQLLoss
from .utils import SoftUpdate

__all__ = ["ContractionConfig", "DBCLoss", "EDPLoss", "IDQLLoss", "SoftUpdate", "contraction_loss", "contraction_term",
           "diffusion_loss"]

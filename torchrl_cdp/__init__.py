"""torchrl_cdp: Contractive Diffusion Policies (Abyaneh et al., ICLR 2026) for TorchRL."""
from .contraction import ContractionConfig
from .modules import EMA, ContractiveDiffusionActor, IDQLSelectionActor, QSelectionActor, make_qvalue_network
from .objectives import DBCLoss, EDPLoss, IDQLLoss

__version__ = "0.1.0"
__all__ = ["ContractionConfig", "ContractiveDiffusionActor", "DBCLoss", "EDPLoss", "EMA", "IDQLLoss", "IDQLSelectionActor", "QSelectionActor",
           "make_qvalue_network", "__version__"]

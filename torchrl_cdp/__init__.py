"""torchrl_cdp: Contractive Diffusion Policies (Abyaneh et al., ICLR 2026) for TorchRL."""
from .modules import EMA, ContractiveDiffusionActor, QSelectionActor, make_qvalue_network
from .objectives import DBCLoss, EDPLoss

__version__ = "0.1.0"
__all__ = ["ContractiveDiffusionActor", "DBCLoss", "EDPLoss", "EMA", "QSelectionActor", "make_qvalue_network",
           "__version__"]

"""torchrl_cdp: Contractive Diffusion Policies (Abyaneh et al., ICLR 2026) for TorchRL."""
from .modules import EMA, ContractiveDiffusionActor
from .objectives import DBCLoss

__version__ = "0.1.0"
__all__ = ["ContractiveDiffusionActor", "DBCLoss", "EMA", "__version__"]

from .activations import Mish, mish
from .denoisers import (
    DENOISERS,
    SEQUENCE_DENOISERS,
    DQLMLPDenoiser,
    ResidualMLPDenoiser,
    make_denoiser,
)
from .layers import SinusoidalTimeEmbedding
from .dit import DIT_PRESETS, DiT1dDenoiser, DiTBlock
from .unet1d import UNET_PRESETS, ConditionalResidualBlock1d, ConditionalUnet1d, Conv1dBlock
from .encoders import (
    ROBOMIMIC_IMAGE_KEYS,
    ImageEncoder,
    MLPEncoder,
    ObservationEncoder,
    ResNet18Encoder,
    SpatialSoftmax,
    center_crop,
    random_crop,
)

__all__ = [
    "Mish", "mish", "DENOISERS", "SEQUENCE_DENOISERS", "DQLMLPDenoiser", "ResidualMLPDenoiser", "SinusoidalTimeEmbedding",
    "make_denoiser", "DIT_PRESETS", "DiT1dDenoiser", "DiTBlock", "UNET_PRESETS", "ConditionalUnet1d",
    "ConditionalResidualBlock1d", "Conv1dBlock", "ROBOMIMIC_IMAGE_KEYS", "ImageEncoder",
    "MLPEncoder", "ObservationEncoder", "ResNet18Encoder", "SpatialSoftmax", "center_crop", "random_crop",
]

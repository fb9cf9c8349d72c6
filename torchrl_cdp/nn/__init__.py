from .activations import Mish, mish
from .denoisers import (
    DENOISERS,
    SEQUENCE_DENOISERS,
    DQLMLPDenoiser,
    ResidualMLPDenoiser,
    SinusoidalTimeEmbedding,
    make_denoiser,
)
from .dit import DIT_PRESETS, DiT1dDenoiser, DiTBlock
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
    "make_denoiser", "DIT_PRESETS", "DiT1dDenoiser", "DiTBlock", "ROBOMIMIC_IMAGE_KEYS", "ImageEncoder",
    "MLPEncoder", "ObservationEncoder", "ResNet18Encoder", "SpatialSoftmax", "center_crop", "random_crop",
]

"""Observation encoders for imitation learning: camera images and low-dimensional state to a condition.

- :class:`ResNet18Encoder`: the ResNet-18 trunk (BasicBlocks 2-2-2-2) with GroupNorm in place of
  BatchNorm, as robomimic and Diffusion Policy train it from scratch (batch statistics would couple
  the samples of a batch, which the Jacobian estimators rule out); ``width`` scales every channel
  count (``1.0``: 64-128-256-512, 11.18M parameters; ``0.125`` is a CPU-sized toy).
- :class:`SpatialSoftmax`: the keypoint head (Levine et al. 2016): ``K`` expected ``(x, y)``
  positions in ``[-1, 1]`` of a softmax over the feature map.
- :class:`ImageEncoder`: one camera, ``uint8 [..., H, W, 3]`` (robomimic layout) -> crop (random in
  training mode, centred in eval mode; 76 of 84 as in Diffusion Policy) -> float CHW in ``[0, 1]``
  -> trunk -> keypoints -> linear features.
- :class:`MLPEncoder`: low-dimensional observations (flattened over their trailing shape).
- :class:`ObservationEncoder`: a TensorDict of the low-dim history ``"observation" [B, T, D]`` and
  camera histories ``[B, T, H, W, 3]`` -> ``[B, out_features]``, one :class:`ImageEncoder` per
  camera; usable as the actor's ``observation_encoder`` (its ``in_keys`` become the actor's).

Call ``.eval()`` on a module that holds an encoder before acting in an environment: random crops
are a training augmentation only.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cdp.nn import ObservationEncoder
    >>> enc = ObservationEncoder(lowdim_dim=9, obs_steps=2, width=0.125)
    >>> obs = TensorDict({
    ...     "observation": torch.randn(4, 2, 9),
    ...     "agentview_image": torch.randint(0, 256, (4, 2, 84, 84, 3), dtype=torch.uint8),
    ...     "robot0_eye_in_hand_image": torch.randint(0, 256, (4, 2, 84, 84, 3), dtype=torch.uint8),
    ... }, batch_size=[4])
    >>> enc(obs).shape, enc.out_features        # 2 steps x (9 low-dim + 2 cameras x 64)
    (torch.Size([4, 274]), 274)
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

from .activations import Mish

__all__ = [
    "ROBOMIMIC_IMAGE_KEYS",
    "random_crop",
    "center_crop",
    "ResNet18Encoder",
    "SpatialSoftmax",
    "ImageEncoder",
    "MLPEncoder",
    "ObservationEncoder",
]

#: robomimic's camera observation keys (robosuite cameras ``agentview`` and ``robot0_eye_in_hand``)
ROBOMIMIC_IMAGE_KEYS = ("agentview_image", "robot0_eye_in_hand_image")


def _pair(value, name) -> tuple[int, int]:
    pair = (value, value) if isinstance(value, int) else tuple(int(v) for v in value)
    if len(pair) != 2 or min(pair) < 1:
        raise ValueError(f"{name} must be a positive int or (height, width), got {value!r}")
    return pair


# --- crops (pure functions on uint8 or float [N, H, W, C] images) -------------------------------

def random_crop(images: torch.Tensor, size: tuple[int, int], generator: torch.Generator | None = None) -> torch.Tensor:
    """An independent uniformly placed ``size`` window of each image ``[N, H, W, C] -> [N, h, w, C]``."""
    n, height, width = images.shape[:3]
    h, w = size
    top = torch.randint(0, height - h + 1, (n,), generator=generator).to(images.device)
    left = torch.randint(0, width - w + 1, (n,), generator=generator).to(images.device)
    # every window as a view [N, H-h+1, W-w+1, C, h, w], then one gather (4x faster than pixel indexing)
    windows = images.unfold(1, h, 1).unfold(2, w, 1)
    return windows[torch.arange(n, device=images.device), top, left].permute(0, 2, 3, 1)


def center_crop(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """The centred ``size`` window of each image ``[N, H, W, C] -> [N, h, w, C]``."""
    height, width = images.shape[1:3]
    top, left = (height - size[0]) // 2, (width - size[1]) // 2
    return images[:, top:top + size[0], left:left + size[1]]


# --- ResNet-18 trunk ------------------------------------------------------------------------------

def _group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with ``channels // 16`` groups (Diffusion Policy's replacement of BatchNorm), at least 1."""
    groups = max(1, channels // 16)
    while channels % groups:
        groups -= 1
    return nn.GroupNorm(groups, channels)


class _BasicBlock(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.norm1 = _group_norm(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.norm2 = _group_norm(out_channels)
        self.shortcut = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
                                          _group_norm(out_channels))
        self.act = nn.ReLU()

    def forward(self, x):
        y = self.act(self.norm1(self.conv1(x)))
        return self.act(self.norm2(self.conv2(y)) + self.shortcut(x))


class ResNet18Encoder(nn.Module):
    """ResNet-18 convolutional trunk with GroupNorm: float ``[N, C, H, W]`` -> feature maps ``[N, 8c, h, w]``.

    Stem ``7x7/2`` conv + ``3x3/2`` max-pool, then four stages of two BasicBlocks with ``c, 2c, 4c, 8c``
    channels (strides 1, 2, 2, 2), ``c = round(64 * width)``; no global pooling and no classifier.
    At ``width=1`` it has torchvision's ``resnet18`` parameter count without ``fc``: 11,176,512.
    """

    def __init__(self, in_channels: int = 3, width: float = 1.0):
        super().__init__()
        if not width > 0:
            raise ValueError(f"width must be > 0, got {width}")
        base = max(1, round(64 * width))
        channels = [base, 2 * base, 4 * base, 8 * base]
        self.stem = nn.Sequential(nn.Conv2d(in_channels, base, 7, 2, 3, bias=False), _group_norm(base), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        stages, prev = [], base
        for i, c in enumerate(channels):
            stride = 1 if i == 0 else 2
            stages.append(nn.Sequential(_BasicBlock(prev, c, stride), _BasicBlock(c, c)))
            prev = c
        self.stages = nn.Sequential(*stages)
        self.in_channels, self.out_channels = in_channels, channels[-1]

    @staticmethod
    def output_size(height: int, width: int) -> tuple[int, int]:
        """Spatial size of the feature map for an input of ``height x width`` (5 halvings, rounded up)."""
        def down(n, k, s, p):
            return (n + 2 * p - k) // s + 1
        h, w = down(height, 7, 2, 3), down(width, 7, 2, 3)
        h, w = down(h, 3, 2, 1), down(w, 3, 2, 1)
        for _ in range(3):
            h, w = down(h, 3, 2, 1), down(w, 3, 2, 1)
        return h, w

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(images))


class SpatialSoftmax(nn.Module):
    """Keypoints of a feature map: ``[N, C, h, w] -> [N, K, 2]`` expected ``(x, y)`` in ``[-1, 1]``.

    A ``1x1`` conv maps the ``C`` channels to ``K = num_keypoints`` maps (``num_keypoints=None``
    keeps the ``C`` channels); each map's softmax over positions (``/ temperature``) weighs the
    pixel-centre coordinates, which run from ``-1`` (left / top) to ``1`` (right / bottom).
    """

    def __init__(self, in_channels: int, num_keypoints: int | None = 32, temperature: float = 1.0):
        super().__init__()
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        self.proj = nn.Conv2d(in_channels, num_keypoints, 1) if num_keypoints else nn.Identity()
        self.num_keypoints = num_keypoints or in_channels
        self.temperature = float(temperature)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        maps = self.proj(features)
        n, k, h, w = maps.shape
        weights = torch.softmax(maps.reshape(n, k, h * w) / self.temperature, dim=-1)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, dtype=maps.dtype, device=maps.device),
                                torch.linspace(-1, 1, w, dtype=maps.dtype, device=maps.device), indexing="ij")
        grid = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1)  # [h*w, 2] (x, y)
        return weights @ grid


def _check_image(name: str, image, size: tuple[int, int], channels: int, extra_dims: int = 0) -> None:
    """ValueError naming ``name`` unless ``image`` is a uint8 ``[..., (T,) H, W, channels]`` tensor."""
    expected = f"[..., {'obs_steps, ' if extra_dims else ''}{size[0]}, {size[1]}, {channels}]"
    if not isinstance(image, torch.Tensor):
        raise TypeError(f"{name} must be a uint8 tensor {expected}, got {type(image).__name__}")
    if image.dtype != torch.uint8:
        raise ValueError(f"{name} must be uint8 (robomimic layout {expected}, values 0-255), got dtype {image.dtype}")
    if image.ndim < 3 + extra_dims or tuple(image.shape[-3:]) != (*size, channels):
        raise ValueError(f"{name} must have shape {expected} (height, width, channels), got {tuple(image.shape)}")


class ImageEncoder(nn.Module):
    """One camera: ``uint8 [..., H, W, 3] -> [..., feature_dim]`` (robomimic's ``VisualCore`` design).

    Args:
        image_size: ``(H, W)`` of the input images (84 in robomimic's image datasets).

    Keyword Args:
        crop_size: crop ``(h, w)`` (or an int): a random window per image in training mode, the
            centred one in eval mode; ``None`` keeps the whole image. 76 for 84-pixel images.
        width: channel multiplier of the :class:`ResNet18Encoder` (1.0 = ResNet-18).
        num_keypoints: :class:`SpatialSoftmax` keypoints (32).
        feature_dim: size of the linear projection of the keypoints (64).
        in_channels: image channels (3).

    Example:
        >>> import torch
        >>> from torchrl_cdp.nn import ImageEncoder
        >>> enc = ImageEncoder(84, crop_size=76, width=0.125).eval()
        >>> images = torch.randint(0, 256, (5, 84, 84, 3), dtype=torch.uint8)
        >>> enc(images).shape
        torch.Size([5, 64])
    """

    def __init__(self, image_size: int | Sequence[int] = 84, *, crop_size: int | Sequence[int] | None = 76,
                 width: float = 1.0, num_keypoints: int = 32, feature_dim: int = 64, in_channels: int = 3):
        super().__init__()
        self.image_size = _pair(image_size, "image_size")
        self.crop_size = None if crop_size is None else _pair(crop_size, "crop_size")
        if self.crop_size is not None and any(c > s for c, s in zip(self.crop_size, self.image_size)):
            raise ValueError(f"crop_size {self.crop_size} is larger than image_size {self.image_size}")
        self.in_channels = int(in_channels)
        self.trunk = ResNet18Encoder(in_channels, width)
        self.keypoints = SpatialSoftmax(self.trunk.out_channels, num_keypoints)
        self.proj = nn.Linear(2 * self.keypoints.num_keypoints, feature_dim)
        self.out_features = int(feature_dim)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """``uint8 [N, H, W, C]`` -> cropped float ``[N, C, h, w]`` in ``[0, 1]`` (random crop in training mode)."""
        if self.crop_size is not None:
            images = random_crop(images, self.crop_size) if self.training else center_crop(images, self.crop_size)
        dtype = self.proj.weight.dtype
        return images.permute(0, 3, 1, 2).to(dtype) / 255.0

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        _check_image("image", images, self.image_size, self.in_channels)
        lead = images.shape[:-3]
        x = self.preprocess(images.reshape(-1, *images.shape[-3:]))
        features = self.proj(self.keypoints(self.trunk(x)).flatten(1))
        return features.reshape(*lead, self.out_features)


class MLPEncoder(nn.Module):
    """Low-dimensional observations ``[..., *in_shape] -> [..., out_features]``: flatten, then an MLP.

    Args:
        in_shape: trailing observation shape, e.g. ``(obs_steps, obs_dim)`` for a history.
        out_features: output size.
        hidden_dims: hidden layer widths (``()`` gives one linear layer).
        activation: hidden-layer activation class (Mish).

    Example:
        >>> import torch
        >>> from torchrl_cdp.nn import MLPEncoder
        >>> MLPEncoder((2, 19), 64)(torch.randn(8, 2, 19)).shape
        torch.Size([8, 64])
    """

    def __init__(self, in_shape: int | Sequence[int], out_features: int, hidden_dims: Sequence[int] = (256, 256),
                 activation: type[nn.Module] = Mish):
        super().__init__()
        self.in_shape = (in_shape,) if isinstance(in_shape, int) else tuple(int(d) for d in in_shape)
        if not self.in_shape or min(self.in_shape) < 1:
            raise ValueError(f"in_shape must be a positive int or shape, got {in_shape!r}")
        layers, width = [], math.prod(self.in_shape)
        for hidden in hidden_dims:
            layers += [nn.Linear(width, hidden), activation()]
            width = hidden
        layers.append(nn.Linear(width, out_features))
        self.mlp = nn.Sequential(*layers)
        self.out_features = int(out_features)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        n = len(self.in_shape)
        if not torch.is_floating_point(observation):
            raise ValueError(f"observation must be a floating-point tensor, got dtype {observation.dtype}")
        if tuple(observation.shape[observation.ndim - n:]) != self.in_shape:
            raise ValueError(f"observation must end with shape {self.in_shape}, got {tuple(observation.shape)}")
        lead = observation.shape[: observation.ndim - n]
        return self.mlp(observation.reshape(*lead, -1))


class ObservationEncoder(nn.Module):
    """Fuses camera and low-dim histories: a TensorDict -> ``[*B, out_features]``.

    Reads ``lowdim_key`` (``float [*B, obs_steps, lowdim_dim]``) and each of ``image_keys``
    (``uint8 [*B, obs_steps, H, W, 3]``), the replay buffer's layout. Each camera has its own
    :class:`ImageEncoder`; per step the low-dim vector and the camera features are concatenated
    (``lowdim_dim + len(image_keys) * image_features`` numbers), and the steps are concatenated
    oldest first, as Diffusion Policy builds its global condition.

    Args:
        lowdim_dim: size of the low-dim observation per step (0: cameras only).
        image_keys: camera keys (default :data:`ROBOMIMIC_IMAGE_KEYS`; ``()``: low-dim only).

    Keyword Args:
        obs_steps: history length ``T`` (2).
        lowdim_key: key of the low-dim history (``"observation"``).
        image_size / crop_size / width / num_keypoints: per-camera :class:`ImageEncoder` settings.
        image_features: per-camera feature size (64).

    Attributes:
        in_keys: the keys read, low-dim first; the actor adopts them when given this encoder.
        out_features: ``obs_steps * (lowdim_dim + len(image_keys) * image_features)``.
    """

    def __init__(self, lowdim_dim: int, image_keys: Sequence[str] = ROBOMIMIC_IMAGE_KEYS, *, obs_steps: int = 2,
                 lowdim_key: str = "observation", image_size: int | Sequence[int] = 84,
                 crop_size: int | Sequence[int] | None = 76, width: float = 1.0, num_keypoints: int = 32,
                 image_features: int = 64):
        super().__init__()
        if lowdim_dim < 0 or obs_steps < 1:
            raise ValueError(f"lowdim_dim must be >= 0 and obs_steps >= 1, got {lowdim_dim} and {obs_steps}")
        self.image_keys = tuple(image_keys)
        if not all(isinstance(k, str) for k in self.image_keys) or len(set(self.image_keys)) != len(self.image_keys):
            raise ValueError(f"image_keys must be distinct strings, got {image_keys!r}")
        if not lowdim_dim and not self.image_keys:
            raise ValueError("ObservationEncoder needs a low-dim observation (lowdim_dim > 0) or image_keys")
        self.lowdim_dim, self.lowdim_key, self.obs_steps = int(lowdim_dim), lowdim_key, int(obs_steps)
        self.image_size = _pair(image_size, "image_size")
        self.image_encoders = nn.ModuleDict({
            key: ImageEncoder(self.image_size, crop_size=crop_size, width=width, num_keypoints=num_keypoints,
                              feature_dim=image_features)
            for key in self.image_keys
        })
        self.in_keys = ([lowdim_key] if lowdim_dim else []) + list(self.image_keys)
        self.out_features = self.obs_steps * (self.lowdim_dim + len(self.image_keys) * int(image_features))

    def forward(self, observation: TensorDictBase | Mapping[str, torch.Tensor]) -> torch.Tensor:
        if not isinstance(observation, (TensorDictBase, Mapping)):
            raise TypeError(f"ObservationEncoder reads a TensorDict with keys {self.in_keys}, "
                            f"got a {type(observation).__name__}")
        present = list(observation.keys(True, True)) if isinstance(observation, TensorDictBase) else list(observation)
        missing = [k for k in self.in_keys if k not in present]
        if missing:
            raise KeyError(f"ObservationEncoder expected keys {self.in_keys}, missing {missing}; "
                           f"the observation holds {sorted(map(str, present))}")
        parts, lead = [], None
        if self.lowdim_dim:
            low = observation[self.lowdim_key]
            expected = (self.obs_steps, self.lowdim_dim)
            if not torch.is_floating_point(low):
                raise ValueError(f"{self.lowdim_key!r} must be a floating-point tensor, got dtype {low.dtype}")
            if low.ndim < 2 or tuple(low.shape[-2:]) != expected:
                raise ValueError(f"{self.lowdim_key!r} must have shape [..., {expected[0]}, {expected[1]}] "
                                 f"(obs_steps, low-dim size), got {tuple(low.shape)}")
            lead = low.shape[:-2]
            parts.append(low)
        for key, encoder in self.image_encoders.items():
            image = observation[key]
            _check_image(repr(key), image, self.image_size, encoder.in_channels, extra_dims=1)
            if image.shape[-4] != self.obs_steps or (lead is not None and image.shape[:-4] != lead):
                want = f"[{', '.join(map(str, lead))}, " if lead is not None else "[..., "
                raise ValueError(f"{key!r} must have shape {want}{self.obs_steps}, {self.image_size[0]}, "
                                 f"{self.image_size[1]}, {encoder.in_channels}] (batch, obs_steps, H, W, C) "
                                 f"to match the other observations, got {tuple(image.shape)}")
            lead = image.shape[:-4]
            parts.append(encoder(image))
        dtype = parts[-1].dtype if self.image_keys else parts[0].dtype
        return torch.cat([p.to(dtype) for p in parts], dim=-1).reshape(*lead, self.out_features)

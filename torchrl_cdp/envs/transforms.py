"""TorchRL transforms that give the evaluation env the observation layout of the data.

:class:`FlattenDictObservation` concatenates the entries of a dict observation into one
``observation`` vector in the order of :func:`torchrl_cdp.data.flat_observation_keys`
(``"observation"`` first, the rest alphabetically, at every nesting level; each leaf
flattened in C order), so the policy sees at evaluation time exactly the vector
:func:`torchrl_cdp.data.flatten_observation` built from the dataset.

``torchrl.envs.CatTensors`` is not used because it sorts its keys by default (putting
``achieved_goal`` before ``observation``) and concatenates leaves without flattening them.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_cdp.data.minari import KeyPath, flat_observation_keys

__all__ = ["FlattenDictObservation"]


def _as_nested_key(path: str | Sequence[str]) -> NestedKey:
    if isinstance(path, str):
        return path
    path = tuple(path)
    if not path:
        raise ValueError("an empty key path names no observation entry")
    return path[0] if len(path) == 1 else path


class FlattenDictObservation(Transform):
    """Concatenate dict-observation leaves ``in_keys`` (in that order) into ``out_key``.

    Each leaf is cast to float32 and flattened past the batch dims; the leaves are then
    removed (and sub-dicts left empty by that), and ``out_key`` holds the vector.
    Build it with :meth:`from_observation_space` to get the data layer's order.

    Examples:
        >>> from tensordict import TensorDict
        >>> import numpy as np
        >>> from torchrl_cdp.data import flatten_observation
        >>> obs = {"desired_goal": np.array([7.0, 8.0]), "observation": np.arange(4.0),
        ...        "achieved_goal": np.array([5.0, 6.0])}
        >>> transform = FlattenDictObservation.from_observation_space(obs)
        >>> transform.in_keys
        ['observation', 'achieved_goal', 'desired_goal']
        >>> td = transform(TensorDict({k: torch.as_tensor(v) for k, v in obs.items()}, []))
        >>> td["observation"]
        tensor([0., 1., 2., 3., 5., 6., 7., 8.])
        >>> bool((td["observation"].numpy() == flatten_observation(obs)).all()), list(td.keys())
        (True, ['observation'])
    """

    invertible = False

    def __init__(self, in_keys: Sequence[str | KeyPath], out_key: NestedKey = "observation") -> None:
        in_keys = [_as_nested_key(key) for key in in_keys]
        if not in_keys:
            raise ValueError("FlattenDictObservation needs at least one in_key")
        super().__init__(in_keys=in_keys, out_keys=[_as_nested_key(out_key)])

    @classmethod
    def from_observation_space(
        cls,
        structure: Any,
        keys: Sequence[str | KeyPath] | None = None,
        out_key: NestedKey = "observation",
    ) -> FlattenDictObservation | None:
        """The transform for a gymnasium ``Dict`` space (or dict / TensorDict) and key selection.

        ``keys`` selects entries as in :func:`~torchrl_cdp.data.flat_observation_keys`.
        Returns ``None`` for a non-dict space, whose observation needs no flattening.
        """
        paths = flat_observation_keys(structure, keys)
        if paths == [()]:
            return None
        return cls(paths, out_key=out_key)

    @property
    def _removed_keys(self) -> list[NestedKey]:
        return [key for key in self.in_keys if key != self.out_keys[0]]

    def _flatten(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict.batch_size
        leaves = []
        for key in self.in_keys:
            leaf = tensordict.get(key, None)
            if leaf is None:
                raise KeyError(
                    f"FlattenDictObservation expected observation entry {key!r}; found "
                    f"{sorted(map(str, tensordict.keys(include_nested=True, leaves_only=True)))}"
                )
            leaves.append(leaf.reshape(*batch_shape, -1).to(torch.float32))
        flat = torch.cat(leaves, dim=-1)
        tensordict.exclude(*self._removed_keys, inplace=True)
        _prune_empty(tensordict, self._removed_keys)
        tensordict.set(self.out_keys[0], flat)
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._flatten(next_tensordict)

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._flatten(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch_ndim = len(observation_spec.shape)
        size = 0
        for key in self.in_keys:
            if key not in observation_spec.keys(True, True):
                raise KeyError(
                    f"FlattenDictObservation expected observation entry {key!r} in the env's "
                    f"observation spec; found {sorted(map(str, observation_spec.keys(True, True)))}"
                )
            size += math.prod(observation_spec[key].shape[batch_ndim:])
        device = observation_spec[self.in_keys[0]].device
        for key in self._removed_keys:
            del observation_spec[key]
        _prune_empty(observation_spec, self._removed_keys)
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*observation_spec.shape, size), dtype=torch.float32, device=device
        )
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(in_keys={self.in_keys}, out_key={self.out_keys[0]!r})"


def _prune_empty(container: TensorDictBase | Composite, removed: Sequence[NestedKey]) -> None:
    """Delete the sub-dicts (deepest first) that removing the ``removed`` leaves emptied."""
    parents = {key[:depth] for key in removed if isinstance(key, tuple) for depth in range(1, len(key))}
    for parent in sorted(parents, key=len, reverse=True):
        parent_key = _as_nested_key(parent)
        if parent_key in container.keys(True) and len(list(container[parent_key].keys())) == 0:
            del container[parent_key]

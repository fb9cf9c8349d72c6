from .actor import ContractiveDiffusionActor
from .ema import EMA
from .gmm import GaussianMixture, make_gmm_actor
from .idql import IDQLSelectionActor, make_value_network
from .q_selection import QSelectionActor, QValueMLP, make_qvalue_network

__all__ = ["ContractiveDiffusionActor", "EMA", "GaussianMixture", "IDQLSelectionActor", "QSelectionActor", "QValueMLP",
           "make_gmm_actor", "make_qvalue_network", "make_value_network"]

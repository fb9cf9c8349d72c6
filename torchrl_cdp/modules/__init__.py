from .actor import ContractiveDiffusionActor
from .ema import EMA
from .gmm import GaussianMixture, make_gmm_actor
from .idql import IDQLSelectionActor, make_value_network
from .offline_baselines import make_bc_actor, make_iql_actor
from .q_selection import QSelectionActor, QValueMLP, make_qvalue_network

__all__ = ["ContractiveDiffusionActor", "EMA", "GaussianMixture", "IDQLSelectionActor", "QSelectionActor", "QValueMLP",
           "make_bc_actor", "make_gmm_actor", "make_iql_actor", "make_qvalue_network", "make_value_network"]

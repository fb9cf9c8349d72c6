"""Measurement helper: every CDP loss built in this process defaults to the training times in
$CDP_TIME_DIST (weighted by $CDP_LOSS_WEIGHTING), so the example scripts run the recipe without
being edited (they do not pass the keywords yet). Used only to produce the tables of docs/recipe.md."""
import functools
import os

from torchrl_cdp.objectives import DBCLoss, EDPLoss, IDQLLoss


def apply(time_distribution=None, loss_weighting=None):
    time_distribution = time_distribution or os.environ.get("CDP_TIME_DIST", "uniform")
    loss_weighting = loss_weighting or os.environ.get("CDP_LOSS_WEIGHTING", "none")
    for cls in (DBCLoss, EDPLoss, IDQLLoss):
        init = getattr(cls, "_recipe_original_init", cls.__init__)
        cls._recipe_original_init = init

        @functools.wraps(init)
        def patched(self, *args, _init=init, **kwargs):
            kwargs.setdefault("time_distribution", time_distribution)
            kwargs.setdefault("loss_weighting", loss_weighting)
            _init(self, *args, **kwargs)

        cls.__init__ = patched
    return time_distribution, loss_weighting

"""Downstream evaluation of frozen encoders: behaviour cloning on Meta-World, as in the paper.

metaworld     headless rendering, MT1 start positions, scripted demonstrations and their cache, rollouts
observations  encoder specs (state, pixels, random:RECIPE, checkpoint) -> features; the feature-API adapter
bc            the behaviour-cloning policy head and its training
runner        MetaWorldConfig, evaluate_metaworld: success rates with Wilson intervals, JSON / table / chart
report        the Markdown table and the bar chart

Importing this package imports neither Meta-World nor MuJoCo; `evaluate_metaworld` does, after choosing
headless rendering.
"""

from mpi_data.eval.bc import BCConfig
from mpi_data.eval.metaworld import PAPER_TASKS, RenderingUnavailable
from mpi_data.eval.runner import MetaWorldConfig, evaluate_metaworld, wilson

__all__ = ["BCConfig", "MetaWorldConfig", "PAPER_TASKS", "RenderingUnavailable", "evaluate_metaworld", "wilson"]

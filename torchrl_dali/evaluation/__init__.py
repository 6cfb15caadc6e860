"""Zero-shot evaluation, rliable reports, identifiability probes and counterfactuals.

The package exports its entry points; everything else is imported from its module, grouped by job:

- **evaluation**: :func:`evaluate` / :func:`select_contexts` (:mod:`~torchrl_dali.evaluation.zero_shot`: a
  few contexts), :func:`evaluate_runs` (:mod:`~torchrl_dali.evaluation.grid_evaluation`: runs over a context
  grid, resumable), :func:`load_run` (:mod:`~torchrl_dali.evaluation.runs`: a run directory to a trained
  agent);
- **rollouts**: :mod:`~torchrl_dali.evaluation.agent_rollouts` (a trained policy's ĉ, h and tokens along
  episodes), :mod:`~torchrl_dali.evaluation.probe` (random-policy episodes, the probe's own L_FD training);
- **statistics**: :mod:`~torchrl_dali.evaluation.scores` (the results table, normalisation, files),
  :mod:`~torchrl_dali.evaluation.aggregate` (:func:`iqm_report`, :func:`poi_report`),
  :mod:`torchrl_dali.linear_probe` (the ridge probe and R², shared with training);
- **reports and plots**: :func:`write_reports` (:mod:`~torchrl_dali.evaluation.reports`),
  :mod:`~torchrl_dali.evaluation.plots`, :mod:`~torchrl_dali.evaluation.study_report`;
- **analyses**: :func:`probe_context` (:mod:`~torchrl_dali.evaluation.identifiability`), :func:`probe_agent`
  (:mod:`~torchrl_dali.evaluation.agent_probe`), :func:`analyse_encoder`
  (:mod:`~torchrl_dali.evaluation.encoder_instrument`), :func:`analyse_counterfactuals`
  (:mod:`~torchrl_dali.evaluation.agent_counterfactual`, on :mod:`~torchrl_dali.evaluation.counterfactual`).

The statistics and plots need the ``eval`` extra (``pip install "torchrl-dali[eval]"``);
they import it lazily, so this package imports without it.
"""

from torchrl_dali.evaluation.agent_counterfactual import analyse_counterfactuals
from torchrl_dali.evaluation.agent_probe import probe_agent
from torchrl_dali.evaluation.aggregate import iqm_report, poi_report
from torchrl_dali.evaluation.encoder_instrument import analyse_encoder
from torchrl_dali.evaluation.grid_evaluation import evaluate_runs
from torchrl_dali.evaluation.identifiability import probe_context
from torchrl_dali.evaluation.reports import write_reports
from torchrl_dali.evaluation.runs import RunLoadError, load_run
from torchrl_dali.evaluation.zero_shot import evaluate, select_contexts

__all__ = [
    "evaluate",
    "select_contexts",
    "evaluate_runs",
    "load_run",
    "RunLoadError",
    "write_reports",
    "iqm_report",
    "poi_report",
    "probe_context",
    "probe_agent",
    "analyse_encoder",
    "analyse_counterfactuals",
]

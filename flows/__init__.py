"""Prefect flows of the BLiSS pipeline: control flow only, over the tasks in `tasks/`.

- `bootstrap(workspace, rounds, config)`: rounds as subflows until the round limit or nothing is pending.
- `round_flow(workspace, number, config)`: one round (paper Algorithm 1).
- `register_scans(workspace, scans, out, round)`: register scan files with a trained round's model.
- `evaluate(workspace, round)`: v2v / v2p of PCA only and PCA + NJF on the eval split.
"""

from flows.bootstrap import bootstrap
from flows.evaluate import evaluate
from flows.register import register_scans
from flows.round import round_flow

__all__ = ["bootstrap", "evaluate", "register_scans", "round_flow"]

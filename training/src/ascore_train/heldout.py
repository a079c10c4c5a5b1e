"""The held-out gate of `ascore-train map` (both methods): a scene file written to a temporary name is evaluated on
the capture's held-out frames, the summary goes into its contract (`accuracy`), and the caller renames it into
place only when enough frames are within 10 cm / 5 deg. The server's capture jobs (issue 17) read that `accuracy`
back from the file before registering it."""

from __future__ import annotations

from pathlib import Path

from .contract import write_contract
from .data import Dataset
from .errors import AscoreError
from .evaluate import evaluate


def gate_on_held_out(
    partial: Path, held: Dataset, contract: dict, holdout: dict, min_pct_10cm_5deg: float, out: Path
) -> dict:
    """Evaluates `partial` on `held`, records the summary in its contract and returns the evaluate report; raises
    AscoreError (naming `out`, which is then not written) when under `min_pct_10cm_5deg`."""
    report = evaluate(partial, held, progress=False)
    summary = report["summary"]
    contract["accuracy"] = {**summary, "source": "held-out frames of this run", "holdout": holdout}
    write_contract(partial, contract)
    reached = summary.get("pct_10cm_5deg") or 0.0
    if reached < min_pct_10cm_5deg:
        raise AscoreError(
            f"{out}: not written: {reached:.1f} % of the {summary['frames']} held-out frames are within "
            f"10 cm / 5 deg (median {summary.get('median_translation_cm')} cm), under the minimum of "
            f"{min_pct_10cm_5deg:g} % (--min-accuracy); map longer or from more frames"
        )
    return report

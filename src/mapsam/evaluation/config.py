"""Settings of the evaluation: how unknown predictions score and which frames count."""

from __future__ import annotations

from dataclasses import dataclass

from mapsam.config import option
from mapsam.evaluation.confusion import UnknownRule


@dataclass
class EvalConfig:
    """Every metrics record holds both ``unknown`` rules; this one is the headline ``miou``."""

    unknown: UnknownRule = option(
        "miss",
        "an unknown prediction on a labelled pixel: 'miss' counts it wrong (mapsam), "
        "'ignore' leaves the pixel out (the thesis' evaluation code)",
    )
    skip_empty_predictions: bool = option(
        False,
        "leave out, per label source, frames whose prediction is entirely unknown (the "
        "thesis' evaluation code; frames whose GT is entirely unknown are never valid)",
    )

"""Input-output polynomial models (NARX), one module per concept: the structure
(`structure`), the model and its simulation (`model`), least-squares fitting
(`least_squares`), structure selection (`frols`, `stlsq`), free-run refinement
(`refine`) and evaluation on a record (`evaluate`). The public names are
re-exported here, and from `jaxcmsd`."""

from .evaluate import (
    FitMetrics as FitMetrics,
    NARXFit as NARXFit,
    evaluate_narx as evaluate_narx,
)
from .frols import FROLSResult as FROLSResult, frols as frols
from .least_squares import fit_narx as fit_narx
from .model import NARXModel as NARXModel
from .refine import RefineResult as RefineResult, refine_free_run as refine_free_run
from .stlsq import stlsq as stlsq
from .structure import NARXStructure as NARXStructure

"""The reproduction of the paper "Nonlinear Identification and Control of Coupled
Mass-Spring-Damper System using Polynomial Structures" as an application of jaxcmsd.

Everything here is built on jaxcmsd's public API only (`jaxcmsd`, `jaxcmsd.systems`,
`jaxcmsd.io`, `jaxcmsd.plot`): the paper's printed numbers and the reproduction's
settings (`TE`, `X0`, `Q_PAPER`, `R_PAPER`, `K1`, `TABLE2`, `table3_matrices`, ...),
its experiment (`paper_experiment`), the studies (identification: `identify_paper`,
`table2`, `table3`, `beyond_paper`, `noise_study`; control: `gains`, `paper_loop`,
`region_of_attraction`; tuning: `tuning_comparison`), each returning a typed result
whose `to_json()` is its section of ``report.json``, and the pipeline that runs them
all and writes the data, figures and reports (`reproduce`, behind
``jaxcmsd reproduce``). [The errata](../ERRATA.md) list what the paper gets wrong.

```python
import jax
from jaxcmsd.paper import ReproduceConfig, reproduce

with jax.enable_x64(True):  # the reproduction runs in float64
    result = reproduce("results", ReproduceConfig(quick=True))
```
"""

from ._constants import (
    A2_COLUMNS as A2_COLUMNS,
    CONTROL_CONVENTION as CONTROL_CONVENTION,
    K1 as K1,
    K2 as K2,
    MULTISINE as MULTISINE,
    N_SAMPLES as N_SAMPLES,
    P0 as P0,
    PERTURBED_FIELDS as PERTURBED_FIELDS,
    Q_PAPER as Q_PAPER,
    R_PAPER as R_PAPER,
    STATE_NAMES as STATE_NAMES,
    TABLE2 as TABLE2,
    TABLE3_A as TABLE3_A,
    TABLE3_B0 as TABLE3_B0,
    TABLE3_B1_AS_PRINTED as TABLE3_B1_AS_PRINTED,
    TABLE3_ITERATIONS as TABLE3_ITERATIONS,
    TE as TE,
    THIRD_ORDER_STEP as THIRD_ORDER_STEP,
    TUNING_EXTENT as TUNING_EXTENT,
    TUNING_HORIZON_S as TUNING_HORIZON_S,
    TUNING_SPREAD as TUNING_SPREAD,
    TUNING_U_MAX as TUNING_U_MAX,
    X0 as X0,
    table3_matrices as table3_matrices,
)
from ._control_studies import (
    B0Summary as B0Summary,
    Gains as Gains,
    K1Comparison as K1Comparison,
    K2Comparison as K2Comparison,
    LoopRun as LoopRun,
    MultisineModels as MultisineModels,
    PaperLoop as PaperLoop,
    RegionOfAttractionRow as RegionOfAttractionRow,
    RegionOfAttractionStudy as RegionOfAttractionStudy,
    designs_for as designs_for,
    gains as gains,
    multisine_models as multisine_models,
    paper_loop as paper_loop,
    region_of_attraction as region_of_attraction,
    roa_finding as roa_finding,
)
from ._experiment import (
    PAPER_X0 as PAPER_X0,
    paper_experiment as paper_experiment,
)
from ._figures import (
    FIGURES as FIGURES,
    plot_closed_loop_states as plot_closed_loop_states,
    plot_control_signals as plot_control_signals,
    plot_identification as plot_identification,
    plot_open_loop as plot_open_loop,
    plot_region_of_attraction as plot_region_of_attraction,
    plot_tuning_history as plot_tuning_history,
    write_adaptive_figure as write_adaptive_figure,
    write_figures as write_figures,
)
from ._markdown import (
    report_markdown as report_markdown,
)
from ._report import (
    ReproduceConfig as ReproduceConfig,
    Reproduction as Reproduction,
    experiment_file as experiment_file,
    reproduce as reproduce,
)
from ._studies import (
    BeyondPaper as BeyondPaper,
    Estimate as Estimate,
    Excitation as Excitation,
    FitSummary as FitSummary,
    Indicators as Indicators,
    NoiseRow as NoiseRow,
    NoiseStudy as NoiseStudy,
    PaperIdentification as PaperIdentification,
    PrintedEntry as PrintedEntry,
    StateFit as StateFit,
    StructureComparison as StructureComparison,
    Table2 as Table2,
    Table2Row as Table2Row,
    Table3 as Table3,
    Table3Row as Table3Row,
    beyond_paper as beyond_paper,
    checkpoints_for as checkpoints_for,
    identify_paper as identify_paper,
    multisine_design as multisine_design,
    noise_study as noise_study,
    table2 as table2,
    table3 as table3,
)
from ._tuning_study import (
    ObjectiveComparison as ObjectiveComparison,
    SeedResult as SeedResult,
    TuningComparison as TuningComparison,
    TuningSetup as TuningSetup,
    tuning_comparison as tuning_comparison,
    tuning_finding as tuning_finding,
)

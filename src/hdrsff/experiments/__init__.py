"""Experiments: the accuracy tables behind the docs and the paper's claims.

* :func:`table1_records` / ``hdrsff experiment table1`` -- the paper's Table 1 (and Figs. 7, 8):
  RMSE (eq. 6) of HDR-SFF and of normal SFF for every Table 1 operator on the simulator's
  ``screw``, ``letter`` and ``chip``, over several seeds.
* :func:`table2_records` / ``hdrsff experiment table2`` -- the paper's Table 2: RMSE after each
  registered tone mapper (SML).
* ``hdrsff experiment materials`` -- the bar plots of Figs. 7 and 8 and the 3-D views of
  Figs. 5, 6 and 9.
* :func:`wlsr_operator_table` -- depth RMSE (in slices) of every focus operator on the two
  WLSR synthetic stacks with reference depth (Cou & Guennebaud 2023), written to
  ``docs/wlsr_operators.md`` by ``hdrsff experiment wlsr``.

The modules, each importing only those above it in this list:

* :mod:`.trials` -- what the tables share: :class:`Settings`, :class:`Trial` and :func:`acquire`
  (one specimen and seed simulated as HDR brackets and as plain auto-exposed frames, written to
  disk and read back), :func:`depth_map` (as :func:`hdrsff.pipeline.reconstruct` does),
  :func:`score` (eq. 6) and the loop over specimens and seeds;
* :mod:`.summary` -- mean ± sd over seeds (:class:`Stat`, :func:`summarise`);
* :mod:`.table1` -- Table 1: records, rows, wins and ``table1.md``;
* :mod:`.table2` -- Table 2: :func:`tonemapped_grey`, records, ranked rows and ``table2.md``;
* :mod:`.plots` -- the figures (Figs. 5-9 and the tone-mapper ranking), matplotlib imported lazily;
* :mod:`.run` -- :func:`run_experiment`: one experiment's CSV, Markdown and PNG files;
* :mod:`.args` -- the command line's lists, seeds and sizes;
* :mod:`.wlsr` -- the WLSR operator table (on its own).

Every name is re-exported here.
"""
from __future__ import annotations

from ..errors import HdrsffError  # noqa: F401
from .args import SIZES, make_settings, parse_list, parse_seeds  # noqa: F401
from .plots import _plt, _save, plot_depth_3d, plot_operator_bars, plot_tonemap_ranking  # noqa: F401
from .run import (  # noqa: F401
    _RUN_FIELDS,
    _RUN_FIELDS_T1,
    _RUN_FIELDS_T2,
    EXPERIMENTS,
    ExperimentResult,
    _check_names,
    _write_text,
    run_experiment,
    write_csv,
)
from .summary import Stat, _operators_of, _per_seed_mean_over_specimens, _specimens_of, summarise  # noqa: F401
from .table1 import (  # noqa: F401
    PAPER_TABLE1_MM,
    PAPER_Z_STEP_MM,
    TABLE1_OPERATORS,
    _bold_pair,
    table1_markdown,
    table1_records,
    table1_rows,
    table1_wins,
)
from .table2 import (  # noqa: F401
    _ABSOLUTE_WARNING,
    PAPER_TABLE2_MM,
    table2_markdown,
    table2_records,
    table2_rows,
    tonemapped_grey,
)
from .trials import (  # noqa: F401
    EXPERIMENT_SPECIMENS,
    Settings,
    Trial,
    _seeds,
    _Ticks,
    _tick,
    _trials,
    _workdir,
    acquire,
    depth_map,
    score,
)
from .wlsr import (  # noqa: F401
    WLSR_OFFSET,
    WLSR_STACKS,
    load_wlsr,
    rmse_vs_reference,
    spike_fraction,
    wlsr_markdown,
    wlsr_operator_table,
)

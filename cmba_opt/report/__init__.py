"""Reports of the paper's experiments: specs, tables, figures, traces, and ``cmba reproduce``."""

from cmba_opt.report.reproduce import NAMES, reproduce

__all__ = ["NAMES", "reproduce"]

"""cmba-opt: model-based adversarial attacks (cMBA) on cooperative multi-agent MuJoCo agents.

See ``README.md`` for the quickstart and ``../shared/DESIGN.md`` for the architecture.
"""

from __future__ import annotations

__version__ = "0.1.0"

from cmba_opt.errors import CmbaError

__all__ = ["CmbaError", "__version__"]

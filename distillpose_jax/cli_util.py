"""Shared command-line behaviour: user errors print one clear line instead of a traceback."""

from __future__ import annotations

import sys


def run(main) -> None:
    from distillpose_jax.config import ConfigError
    from distillpose_jax.convert import WeightImportError
    from distillpose_jax.data.sevenscenes import DatasetError
    from distillpose_jax.localization import LocalizeError

    try:
        main()
    except (DatasetError, ConfigError, WeightImportError, LocalizeError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)

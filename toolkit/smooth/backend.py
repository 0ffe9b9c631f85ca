"""The optional GTSAM dependency, imported in one place: a missing install is a one-line error."""

from __future__ import annotations

from types import ModuleType

from toolkit.errors import DependencyError

INSTALL_HINT = "install it with: pip install 'gtsam>=4.3' (or the extra: pip install -e '.[smoother]')"


def require_gtsam() -> ModuleType:
    """The gtsam module; DependencyError naming the install command when it is not installed."""
    try:
        import gtsam
    except ImportError as err:
        raise DependencyError(
            f"the smoother needs the gtsam package, which is not installed ({err}); {INSTALL_HINT}"
        ) from None
    return gtsam

"""The pydantic API this package is written against: pydantic's v1 API, from either major version.

Ubuntu 24.04 (noble, ROS 2 Jazzy) ships ``python3-pydantic`` 1.10.14; pydantic 2 (PyPI, newer
distributions) carries the same API as ``pydantic.v1``. Writing against that API keeps one code
path that runs on the system packages of a Jazzy machine (rosdep key ``python3-pydantic``) and on a
pip install alike. See the README, "Schemas and validation".
"""

try:  # pydantic >= 2 (and 1.10.17+, which added the alias)
    import pydantic.v1 as pd
    from pydantic.v1.error_wrappers import ErrorWrapper
except ImportError:  # pragma: no cover - pydantic 1.10.x before the alias (noble)
    import pydantic as pd
    from pydantic.error_wrappers import ErrorWrapper

if not pd.VERSION.startswith("1."):  # pragma: no cover - a broken install
    raise ImportError(f"tet_adaptive_ros needs the pydantic v1 API, found pydantic {pd.VERSION}")

__all__ = ["pd", "ErrorWrapper"]

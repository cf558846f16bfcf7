"""Declarative schemas of everything a user hands the package, safe reading and resource limits.

Scene files, the ``simulation:`` block, the node's parameters and tree-file metadata are declared
once per key (type, range, unit, default, description) in :mod:`.scene`, :mod:`.simulation` and
:mod:`.node`; the validators, the error messages, ``SimConfig``'s defaults and the documentation
(``tet-adaptive schema``, the README table) all come from them. :mod:`.files` reads YAML and other
files safely, :mod:`.limits` refuses oversized builds before any work. Written against pydantic's
v1 API, which pydantic 1.10 (Ubuntu noble) and 2.x both provide.
"""

from .types import InputError, check_field, one_line, parse  # noqa: F401

__all__ = ["parse", "check_field", "one_line"]

"""Documentation generated from the schemas: ``tet-adaptive schema`` and the README tables.

One row per key: its dotted path, type, range, unit, default and description, all read from
the declarations. Alternatives (``body`` by ``kind``, regions by ``shape``) are merged into one
set of rows; a key that only some alternatives have says which in its description.
"""

import json
from dataclasses import asdict, dataclass

from .types import Leaf, Seq, Strict, Tagged, fmt_number


@dataclass
class Row:
    """One documented key."""

    key: str
    type: str
    range: str
    unit: str
    default: str
    description: str


def _default_text(field):
    if field.required:
        return "required"
    value = field.default
    if value is None:
        return "unset"
    if isinstance(value, Strict):
        return ""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (int, float)):
        return fmt_number(value)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(fmt_number(v) if isinstance(v, (int, float)) else str(v) for v in value) + "]"
    if value == "":
        return '""'
    return str(value)


def _variants(t):
    """``[(label, model)]`` of a dispatching type, or None for a plain type."""
    if isinstance(t, type) and issubclass(t, Tagged):
        labels = {}
        for tag, model in t.choices.items():
            labels.setdefault(model, []).append(tag)
        return [("/".join(tags), model) for model, tags in labels.items()]
    if hasattr(t, "variants"):
        return t.variants()
    return None


def _leaf_row(key, t, field, note=""):
    desc = (field.field_info.description or "") if field is not None else ""
    if note:
        desc = f"({note}) {desc}".strip()
    unit = getattr(t, "unit", "") or ""
    tt = t.type_text() if hasattr(t, "type_text") else getattr(t, "__name__", str(t))
    rng = t.range_text() if hasattr(t, "range_text") else ""
    return Row(key, tt, rng, unit, _default_text(field) if field is not None else "", desc)


def _rows_of_type(key, t, field, note=""):
    """Rows of a value of type ``t`` at ``key`` (recursing into models, variants and lists)."""
    if isinstance(t, type) and issubclass(t, Seq) and (_variants(t.item) or
                                                       (isinstance(t.item, type) and issubclass(t.item, Strict))):
        desc = (field.field_info.description or "") if field is not None else ""
        yield Row(key, "list of mappings", f"0..{t.max_len} items", "", _default_text(field) if field else "",
                  f"({note}) {desc}".strip() if note else desc)
        yield from _rows_of_type(f"{key}[]", t.item, None)
        return
    variants = _variants(t)
    if variants is not None:
        if field is not None:
            yield Row(key, "mapping", "", "", "", (field.field_info.description or "") +
                      (f" ({note})" if note else ""))
        yield from _merged_rows(key, variants, getattr(t, "key", None), t)
        return
    if isinstance(t, type) and issubclass(t, Strict):
        if field is not None:
            desc = field.field_info.description or (t.__doc__ or "").strip().split("\n")[0]
            yield Row(key, "mapping", "", "", "", f"({note}) {desc}".strip() if note else desc)
        if not getattr(t, "doc_inline", False):
            yield from model_rows(t, key)
        return
    yield _leaf_row(key, t, field, note)


def _merged_rows(prefix, variants, tag_key, dispatch):
    """Rows of the union of the variants' keys, each noting the variants it belongs to."""
    order, owners, words = {}, {}, {}
    for label, model in variants:
        for name, f in model.__fields__.items():
            order.setdefault(name, f)
            owners.setdefault(name, []).append(label)
            for w in getattr(f.type_, "values", ()):  # a tag word of each variant (shape: box ...)
                words.setdefault(name, []).append(w) if w not in words.get(name, []) else None
    if tag_key is not None:
        yield Row(f"{prefix}.{tag_key}", " | ".join(dispatch.choices), "", "", dispatch.default or "required",
                  "picks the alternative")
    what = getattr(dispatch, "variant_word", tag_key or "form")
    for name, f in order.items():
        if name == tag_key:
            continue
        labels = owners[name]
        note = "" if len(labels) == len(variants) else f"{what}: {', '.join(labels)}"
        if name in words and len(words[name]) > 1 and len(labels) > 1:
            yield Row(f"{prefix}.{name}", " | ".join(words[name]), "", "", _default_text(f), f"({note}) "
                      "picks the shape" if note else "picks the shape")
            continue
        yield from _rows_of_type(f"{prefix}.{name}", f.type_, f, note)


def model_rows(model, prefix=""):
    """Every documented key below ``model`` (a Strict model), depth first, in declaration order."""
    for name, f in model.__fields__.items():
        key = f"{prefix}.{name}" if prefix else name
        yield from _rows_of_type(key, f.type_, f)


def rows_for(model_or_type, prefix=""):
    """Rows of a model or a dispatching type (e.g. the scene's ``Stiffness``)."""
    if isinstance(model_or_type, type) and issubclass(model_or_type, Strict):
        return list(model_rows(model_or_type, prefix))
    return list(_rows_of_type(prefix, model_or_type, None))


def _cell(text):
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown_table(rows):
    """Format rows as a GitHub markdown table."""
    out = ["| key | type | range | unit | default | description |", "|---|---|---|---|---|---|"]
    for r in rows:
        out.append("| " + " | ".join(_cell(x) if i else f"`{_cell(x)}`" for i, x in
                                     enumerate((r.key, r.type, r.range, r.unit, r.default, r.description))) + " |")
    return "\n".join(out)


def text_table(rows):
    """Format rows as plain text, one key per line (for a terminal)."""
    out = []
    for r in rows:
        bits = [r.type]
        if r.range:
            bits.append(r.range)
        if r.unit:
            bits.append(r.unit)
        if r.default:
            bits.append(r.default if r.default == "required" else f"default {r.default}")
        out.append(f"{r.key}: {', '.join(bits)}" + (f" -- {r.description}" if r.description else ""))
    return "\n".join(out)


def json_rows(rows):
    """Format rows as a JSON array of objects."""
    return json.dumps([asdict(r) for r in rows], indent=1)


def sections():
    """``{name: rows}`` of every documented schema: scene, simulation, node, tree."""
    from ..tree import member_rows
    from .node import NodeParams
    from .scene import Scene
    from .simulation import Simulation
    scene_rows = [r for r in model_rows(Scene) if not r.key.startswith("simulation")]
    return {"scene": scene_rows, "simulation": list(model_rows(Simulation, "simulation")),
            "node": list(model_rows(NodeParams)), "tree": member_rows()}


__all__ = ["Row", "model_rows", "rows_for", "markdown_table", "text_table", "json_rows", "sections",
           "Leaf"]

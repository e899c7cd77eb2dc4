"""The evaluation's text table, rendered from the fields of ``Scores`` and their metadata.

Every field with an ``order`` is a row (fields of one ``order`` share it, their values
joined by `` / ``), a field of rows with a ``table`` is a table after the rows; labels and
values are the fields' ``row`` and ``text`` templates (``scores.metric``) formatted with the
score dict's keys (those of the field's own block first), ``value`` (``mean``, ``se`` /
``std`` for an estimate; ``level`` for a coverage row), ``bound`` (`` (a lower bound)`` where
the log-likelihood is one) and ``with_conditioner`` (`` / KIND`` for a learned model). A new
field with an ``order`` is shown without a change here.
"""

from __future__ import annotations

__all__ = ["render", "sbc_rows", "tarp_rows"]

from collections.abc import Mapping
from typing import Any

from flowbelief.evaluation.scores import (
    PAIRS,
    Block,
    Coverage,
    Sbc,
    Scores,
    Slot,
    Tarp,
    slots,
)

SBC_SHOWN = 4  # SBC rows of at most this many dimensions; beyond, the worst SBC_WORST
SBC_WORST = 3


def render(scores: Scores, learned: bool) -> list[str]:
    """The lines of ``flowbelief evaluate``'s table of ``scores``.

    Args:
        scores: the evaluation.
        learned: whether the model is a learned one (``registry.kind(model).learned``): its
            row then names the conditioner too.
    """
    context = {**scores.to_dict(),
               "bound": " (a lower bound)" if scores.log_likelihood_is_bound else "",
               "with_conditioner": ""}
    if learned and scores.run is not None:
        context["with_conditioner"] = f" / {scores.run.conditioner}"
    rows: dict[tuple[int, int], list[tuple[str, str]]] = {}
    tables: list[tuple[int, list[str]]] = []
    _collect(scores, context, rows, tables)
    merged = [(parts[0][0], " / ".join(text for _, text in parts))
              for _, parts in sorted(rows.items())]
    width = max(len(label) for label, _ in merged)
    lines = [f"{label:<{width}}  {text}" for label, text in merged]
    for _, table in sorted(tables, key=lambda t: t[0]):
        lines += table
    return lines


def _collect(block: Block, context: Mapping[str, Any],
             rows: dict[tuple[int, int], list[tuple[str, str]]],
             tables: list[tuple[int, list[str]]]) -> None:
    """Add the rows and tables of ``block``'s fields (and of its blocks') to ``rows`` (by
    ``(order, line)``: ``[(label, text)]``, a coverage's levels on lines of their own) and
    ``tables`` (``(order, lines)``)."""
    for slot in slots(type(block)):
        value = getattr(block, slot.name)
        if value is None:
            continue
        order = slot.meta.get("order")
        if slot.meta.get("table"):
            if value:  # an empty table is not shown
                tables.append((order or 0, _table(slot, value)))
        elif order is not None:
            if slot.meta.get("shown") == "nonzero" and not value:
                continue
            for line, (label, text) in enumerate(_rows(slot, value, context)):
                rows.setdefault((order, line), []).append((label, text))
        elif isinstance(value, Block):
            _collect(value, context if type(value).INLINE else {**context, **value.to_dict()},
                     rows, tables)


def _rows(slot: Slot, value: object, context: Mapping[str, Any]) -> list[tuple[str, str]]:
    """The ``(label, text)`` rows of one field."""
    if isinstance(value, Sbc):
        return sbc_rows(value)
    if isinstance(value, Tarp):
        return tarp_rows(value)
    meta = slot.meta
    row = meta.get("row") or meta["label"] + (f" ({meta['unit']})" if meta["unit"] else "")
    if slot.kind is Coverage:
        text = meta.get("text") or "{value:.3f}"
        return [(row.format_map({**context, "level": level}),
                 text.format_map({**context, "value": fraction}))
                for level, fraction in value.items()]
    if slot.kind in PAIRS:
        default = "{mean:.4f} +- {" + ("se" if "se" in value.parts() else "std") + ":.4f}"
        local = {**context, **value.parts()}
    else:
        default = "{value:.4f}" if slot.kind is float else "{value}"
        local = {**context, "value": value}
    return [(row.format_map(local), (meta.get("text") or default).format_map(local))]


def _verdict(verdict: str, direction: str | None) -> str:
    """``biased (belief too high)``, ``calibrated``, ..."""
    return f"{verdict} (belief too {direction})" if direction else verdict


def sbc_rows(sbc: Sbc) -> list[tuple[str, str]]:
    """The ``(label, text)`` rows of the SBC: the worst p-value of its dimensions and the
    verdict, then chi-square / KS p-values and the verdict of each dimension (of the
    ``SBC_WORST`` worst beyond ``SBC_SHOWN`` dimensions; all are in the JSON)."""
    dims = sbc.dimensions
    many = len(dims) > SBC_SHOWN
    shown = sorted(dims, key=lambda d: d.p)[:SBC_WORST] if many else dims
    rows = [(f"SBC, worst of {len(dims)} dims" + (" (all: --json)" if many else ""),
             f"p = {sbc.worst_p:.3g} (dim {sbc.worst_dim}): "
             f"{_verdict(sbc.verdict, sbc.direction)}; {sbc.pairs} pairs x {sbc.samples} "
             "draws")]
    rows += [(f"SBC dim {d.dim}: chi-square p / KS p",
              f"{d.chi2_p:.3g} / {d.ks_p:.3g}: {_verdict(d.verdict, d.direction)}")
             for d in shown]
    return rows


def tarp_rows(tarp: Tarp) -> list[tuple[str, str]]:
    """The ``(label, text)`` row of TARP: its largest deviation, KS p-value, verdict."""
    return [("TARP: max |ECP - alpha|",
             f"{tarp.max_deviation:.3f} (KS p = {tarp.ks_p:.3g}): {tarp.verdict}")]


def _table(slot: Slot, rows: tuple[Block, ...]) -> list[str]:
    """A field of rows as a table: a blank line, its heading, the columns' headers, a line
    per row (a row's absent cells, in a run, replaced by its class's ``ABSENT``)."""
    kind = slot.item
    columns = [s for s in slots(kind) if s.meta.get("column")]
    lines = ["", slot.meta["table"],
             " ".join(f"{s.meta['column'][0]:>{s.meta['column'][1]}}" for s in columns)]
    for row in rows:
        cells: list[str] = []
        absent = False
        for s in columns:
            value = getattr(row, s.name)
            if value is None:
                if not absent:
                    cells.append(kind.ABSENT)
                absent = True
                continue
            absent = False
            local = value.parts() if s.kind in PAIRS else {"value": value}
            cells.append(s.meta["text"].format_map(local))
        lines.append(" ".join(cells))
    return lines

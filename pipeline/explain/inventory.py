"""What the lab can carry out: an inventory, and the search states and values it allows.

An inventory belongs to one task (params.yaml `advise.inventory.<task>`, a serve request's
`inventory`, `whyfail predict --inventory FILE`); docs/advise.md shows the format:

    variables:                      # per model variable the robot sets (all keys optional)
      <continuous>: {range: [min, max], step: s}  # reachable range (SI units, closed), resolution
      <categorical>: {categories: [A, B]}         # the categories the lab has (any case)
    objects:                        # things the lab has, each setting several variables at once
      - {name: <its name>, <variable>: <value>, <variable>: <value>, ...}

A correction moves only within it:
  * a continuous variable goes to an interval only if some value of the interval (the
    model's interval, within the trained range) lies inside the reachable range and on the
    step's grid (a multiple of the step); the advised value is the point the Advisor would
    choose (`nearest_inside`), clipped into the range and rounded to the nearest multiple of
    the step that stays inside both the interval and the range (a tie goes to the value
    nearer the plan);
  * a categorical (or ordinal) variable takes only the categories listed;
  * the variables the objects name (their union: every object names the same ones) change
    together: a correction that changes any of them sets all of them to one object's
    values, and the answer names that object. Their allowed states are those some object has.
A plan's own values are taken as given (the inventory limits what the advice changes).
Every mistake is an InventoryError naming the task, the variable or object, and why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from pipeline.errors import QueryError
from pipeline.tasks import TaskSpec, match_category

# Tolerance (in steps) when counting multiples of a step inside an interval: 0.03 / 0.005 is
# 5.999999999999999 in binary floating point; every candidate is checked exactly afterwards.
_STEP_FUZZ = 1e-9
_VARIABLE_KEYS = ("range", "step", "categories")


class InventoryError(QueryError):
    """An inventory that does not fit the task or that no correction can satisfy."""


@dataclass(frozen=True)
class Reach:
    """What the lab can do with one variable."""

    # Reachable [min, max] in the variable's SI unit (closed); None: the trained range.
    range: tuple[float, float] | None = None
    # Resolution: advised values are multiples of it (SI unit); None: any value.
    step: float | None = None
    # Categories the lab has (spelled as in the spec); None: all of them.
    categories: tuple[str, ...] | None = None


@dataclass(frozen=True)
class LabObject:
    """One object the lab has (a container), and the values it sets."""

    name: str
    values: tuple[tuple[str, Any], ...]

    def get(self, var: str) -> Any:
        return dict(self.values)[var]


@dataclass(frozen=True)
class Inventory:
    """One task's inventory, checked against the spec (`parse_inventory`)."""

    task: str
    variables: tuple[tuple[str, Reach], ...] = ()
    objects: tuple[LabObject, ...] = ()

    @property
    def object_variables(self) -> tuple[str, ...]:
        """The variables the objects set (in spec order)."""
        return tuple(v for v, _ in self.objects[0].values) if self.objects else ()

    def reach(self, var: str) -> Reach | None:
        return dict(self.variables).get(var)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.variables:
            out["variables"] = {v: {k: (list(x) if isinstance(x, tuple) else x) for k, x in vars(r).items() if x is not None}
                                for v, r in self.variables}
        if self.objects:
            out["objects"] = [{"name": o.name, **dict(o.values)} for o in self.objects]
        return out


def _number(x: Any, where: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
        raise InventoryError(f"{where}: {x!r} is not a finite number")
    return float(x)


def parse_inventory(spec: TaskSpec, raw: Any, where: str = "inventory") -> Inventory:
    """`raw` (a mapping as in the module docstring) checked against `spec`: unknown keys,
    variables the robot cannot set, categories the task does not know, ranges upside down or
    outside the physically plausible range, non-positive steps, objects naming different
    variables: InventoryError naming `where`, the variable or object, and the value."""
    if raw is None:
        return Inventory(spec.name)
    if isinstance(raw, Inventory):
        return raw
    if not isinstance(raw, Mapping):
        raise InventoryError(f"{where}: expected an object with 'variables' and/or 'objects', got {type(raw).__name__}")
    unknown = sorted(set(raw) - {"variables", "objects"})
    if unknown:
        raise InventoryError(f"{where}: unknown key(s) {', '.join(map(str, unknown))}; keys: variables, objects")
    model_vars = {v.name: v for v in spec.model_variables}
    settable = [v.name for v in spec.model_variables if v.actionable]

    def variable(name: Any, at: str):
        if name not in model_vars:
            raise InventoryError(f"{at}: task {spec.name!r} has no model variable {name!r}; variables the robot "
                                 f"sets: {', '.join(settable)}")
        var = model_vars[name]
        if not var.actionable:
            raise InventoryError(f"{at}: {name} is not set by the robot (the spec marks it not actionable); "
                                 f"variables the robot sets: {', '.join(settable)}")
        return var

    def category(var, x: Any, at: str) -> str:
        c = match_category(var.categories, x) if isinstance(x, str) else None
        if c is None:
            raise InventoryError(f"{at}: {x!r} is not a {var.name} of task {spec.name!r}; valid: {', '.join(var.categories)}")
        return c

    reaches: dict[str, Reach] = {}
    for name, r in (raw.get("variables") or {}).items():
        at = f"{where}.variables.{name}"
        var = variable(name, at)
        if not isinstance(r, Mapping):
            raise InventoryError(f"{at}: expected an object with {', '.join(_VARIABLE_KEYS)}, got {type(r).__name__}")
        bad = sorted(set(r) - set(_VARIABLE_KEYS))
        if bad:
            raise InventoryError(f"{at}: unknown key(s) {', '.join(map(str, bad))}; keys: {', '.join(_VARIABLE_KEYS)}")
        if var.is_continuous:
            if "categories" in r:
                raise InventoryError(f"{at}: {name} is continuous: give range and step, not categories")
            rng = None
            if r.get("range") is not None:
                pair = r["range"]
                if not isinstance(pair, Sequence) or isinstance(pair, str) or len(pair) != 2:
                    raise InventoryError(f"{at}.range: expected [min, max] in {var.unit}, got {pair!r}")
                lo, hi = _number(pair[0], f"{at}.range"), _number(pair[1], f"{at}.range")
                if lo > hi:
                    raise InventoryError(f"{at}.range: min {lo:g} is above max {hi:g} ({var.unit})")
                if var.physical_range and not (var.physical_range[0] <= lo and hi <= var.physical_range[1]):
                    plo, phi = var.physical_range
                    raise InventoryError(f"{at}.range: [{lo:g}, {hi:g}] {var.unit} is outside the physically plausible "
                                         f"range [{plo:g}, {phi:g}] {var.unit} of {name} (centimetres typed as metres?)")
                rng = (lo, hi)
            step = None
            if r.get("step") is not None:
                step = _number(r["step"], f"{at}.step")
                if not step > 0:
                    raise InventoryError(f"{at}.step: {step:g} must be positive ({var.unit})")
            reaches[name] = Reach(range=rng, step=step)
        else:
            if "range" in r or "step" in r:
                raise InventoryError(f"{at}: {name} is categorical: give categories, not range or step")
            cats = r.get("categories")
            if cats is None:
                reaches[name] = Reach()
                continue
            if isinstance(cats, str) or not isinstance(cats, Sequence):
                raise InventoryError(f"{at}.categories: expected a list of {name} names, got {cats!r}")
            got = tuple(dict.fromkeys(category(var, c, f"{at}.categories") for c in cats))
            if not got:
                raise InventoryError(f"{at}.categories: empty: no {name} is available, so no correction can set it")
            reaches[name] = Reach(categories=tuple(c for c in var.categories if c in got))

    objects: list[LabObject] = []
    names_of: tuple[str, ...] | None = None
    raw_objects = raw.get("objects") or []
    if isinstance(raw_objects, (str, Mapping)) or not isinstance(raw_objects, Sequence):
        raise InventoryError(f"{where}.objects: expected a list of objects, got {type(raw_objects).__name__}")
    for k, o in enumerate(raw_objects):
        at = f"{where}.objects[{k}]"
        if not isinstance(o, Mapping):
            raise InventoryError(f"{at}: expected an object {{name: ..., variable: value, ...}}, got {type(o).__name__}")
        label = o.get("name", f"object {k + 1}")
        if not isinstance(label, str) or not label.strip():
            raise InventoryError(f"{at}.name: expected a non-empty string, got {label!r}")
        at = f"{where}.objects[{k}] ({label})"
        if any(x.name == label for x in objects):
            raise InventoryError(f"{at}: two objects named {label!r}")
        values = {}
        for name, x in o.items():
            if name == "name":
                continue
            var = variable(name, at)
            if name in reaches:
                raise InventoryError(f"{at}: {name} is set by the objects; it cannot also have an entry under variables")
            if var.is_continuous:
                x = _number(x, f"{at}.{name}")
                if var.physical_range and not var.physical_range[0] <= x <= var.physical_range[1]:
                    plo, phi = var.physical_range
                    raise InventoryError(f"{at}.{name}: {x:g} {var.unit} is outside the physically plausible range "
                                         f"[{plo:g}, {phi:g}] {var.unit}")
                values[name] = x
            else:
                values[name] = category(var, x, f"{at}.{name}")
        order = tuple(v for v in model_vars if v in values)
        if not order:
            raise InventoryError(f"{at}: names no variable; an object sets variables such as {', '.join(settable)}")
        if names_of is None:
            names_of = order
        elif order != names_of:
            raise InventoryError(f"{at}: names {', '.join(order)}; every object names the same variables as the "
                                 f"first: {', '.join(names_of)}")
        objects.append(LabObject(label, tuple((v, values[v]) for v in order)))
    return Inventory(spec.name, tuple((v, reaches[v]) for v in model_vars if v in reaches), tuple(objects))


# --- values and states the inventory allows, for one model ------------------------------
def span(reach: Reach | None, iv, i: int) -> tuple[float, float] | None:
    """[a, b]: the part of interval i of `iv` (its bounds, within the trained range) inside
    the reachable range, or None when they do not meet. The interval's lower edge belongs to
    the interval below it (intervals are (lo, hi], the first [lo, hi])."""
    lo, hi = iv.bounds(i)
    if reach is not None and reach.range is not None:
        lo, hi = max(lo, reach.range[0]), min(hi, reach.range[1])
    return (lo, hi) if lo <= hi else None


def _inside(iv, i: int, a: float, b: float, x: float) -> bool:
    return a <= x <= b and iv.index(x)[0] == i


def place(reach: Reach | None, iv, i: int, target: float, planned: float) -> float | None:
    """The value to advise in interval i of `iv`: `target` (the Advisor's point of the
    interval) moved into the reachable range and onto the step's grid, staying inside the
    interval; None when no such value exists (the interval is not allowed)."""
    sp = span(reach, iv, i)
    if sp is None:
        return None
    a, b = sp
    step = reach.step if reach is not None else None
    if step is None:
        x = min(max(float(target), a), b)
        if not _inside(iv, i, a, b, x):  # on the lower edge, which is the interval below's
            x = math.nextafter(x, math.inf)
        return x if _inside(iv, i, a, b, x) else None

    def at(k: int) -> float:
        return round(k * step, 12)

    k_lo, k_hi = math.ceil(a / step - _STEP_FUZZ), math.floor(b / step + _STEP_FUZZ)
    while k_lo <= k_hi and not _inside(iv, i, a, b, at(k_lo)):
        k_lo += 1
    while k_hi >= k_lo and not _inside(iv, i, a, b, at(k_hi)):
        k_hi -= 1
    if k_lo > k_hi:
        return None
    k0 = math.floor(target / step)
    best = None
    for k in (k0, k0 + 1):
        k = min(max(k, k_lo), k_hi)
        # Distances rounded as the grid is (0.0175 lies as far from 0.015 as from 0.02).
        key = (round(abs(at(k) - target), 12), round(abs(at(k) - planned), 12))
        if best is None or key < best[0]:
            best = (key, k)
    return at(best[1])


@dataclass(frozen=True)
class Allowed:
    """An inventory resolved against one model: the search's restriction and the objects'
    states."""

    inventory: Inventory
    # SearchSettings.allowed and .joint.
    allowed: tuple[tuple[str, tuple[str, ...]], ...]
    joint: tuple[tuple[tuple[str, ...], frozenset[tuple[str, ...]]], ...]
    # The objects' variables the model holds, and per object its states of them.
    object_names: tuple[str, ...]
    object_states: tuple[tuple[str, ...], ...]

    @property
    def key(self) -> tuple:
        return (self.allowed, self.joint)

    def value(self, model, var: str, state: str, planned: Any, target: Any) -> Any:
        """The advised value of `var` in `state` (a continuous one on the grid, None if none)."""
        if var not in model.intervals:
            return state
        iv = model.intervals[var]
        return place(self.inventory.reach(var), iv, list(iv.labels).index(state), target, planned)

    def choose_object(self, model, states: Mapping[str, str], plan: Mapping[str, Any]) -> LabObject | None:
        """The object whose states are `states` on its variables, nearest the plan (sum over
        continuous variables of |value - planned| / trained span; then inventory order)."""
        names = self.object_names
        want = tuple(states.get(v) for v in names)
        best = None
        for k, (o, st) in enumerate(zip(self.inventory.objects, self.object_states)):
            if any(w is not None and w != s for w, s in zip(want, st)):
                continue
            d = 0.0
            for v in names:
                if v in model.intervals and isinstance(plan.get(v), float):
                    e = model.intervals[v].edges
                    d += abs(o.get(v) - plan[v]) / (e[-1] - e[0])
            if best is None or (d, k) < best[0]:
                best = ((d, k), o)
        return best[1] if best else None


def resolve(inventory: Inventory, model, where: str = "inventory") -> Allowed:
    """The states `inventory` allows in `model`; InventoryError naming the variable when one
    has no allowed state (no interval meets its range on its grid, or no category is left)."""
    allowed: list[tuple[str, tuple[str, ...]]] = []
    for var, reach in inventory.variables:
        if var not in model.nodes:
            continue
        states = list(model.states(var))
        if var in model.intervals:
            iv = model.intervals[var]
            ok = tuple(s for i, s in enumerate(states) if place(reach, iv, i, iv.midpoint(i), iv.midpoint(i)) is not None)
            if not ok:
                unit = iv.unit
                lo, hi = iv.edges[0], iv.edges[-1]
                why = []
                if reach.range is not None and (reach.range[1] < lo or reach.range[0] > hi):
                    why.append(f"its range [{reach.range[0]:g}, {reach.range[1]:g}] {unit} lies outside the trained "
                               f"range [{lo:g}, {hi:g}] {unit}")
                else:
                    why.append(f"no multiple of its step {reach.step:g} {unit} lies inside an interval of the model "
                               f"within {'[%g, %g] %s' % (*reach.range, unit) if reach.range else 'the trained range'}")
                raise InventoryError(f"{where}.variables.{var}: no value the lab can reach: {why[0]}; "
                                     f"intervals: {iv.describe()} ({iv.printed_unit})")
        else:
            ok = tuple(s for s in states if reach.categories is None or s in reach.categories)
            if not ok:
                raise InventoryError(f"{where}.variables.{var}: none of {', '.join(reach.categories)} is a state of "
                                     f"the model's {var} ({', '.join(states)})")
        allowed.append((var, ok))
    joint = []
    object_states: list[tuple[str, ...]] = []
    if inventory.objects:
        names = tuple(v for v in inventory.object_variables if v in model.nodes)
        for o in inventory.objects:
            st, _ = model.to_states({v: o.get(v) for v in names})
            object_states.append(tuple(st[v] for v in names))
        for j, v in enumerate(names):
            seen = {s[j] for s in object_states}
            allowed.append((v, tuple(x for x in model.states(v) if x in seen)))
        if names:
            joint.append((names, frozenset(object_states)))
    else:
        names = ()
    return Allowed(inventory, tuple(allowed), tuple(joint), names, tuple(object_states))

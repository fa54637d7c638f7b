"""Object identities of the tabletop benchmark: geometry and appearance (LIBERO's object names).

Every identity differs from the others in shape (can, box, bottle, carton), colour and pattern, so
the ten LIBERO-Object targets are visually distinct at 128 x 128.
"""

from __future__ import annotations

from dataclasses import replace

from predroute.data.tabletop.world import Body, Part

WHITE = (0.93, 0.92, 0.88)
BLACK = (0.08, 0.08, 0.09)
GREY = (0.62, 0.62, 0.64)


def _can(name, r, h, color, color2, pattern, top=GREY) -> Body:
    return Body(name, (Part("cyl", 0, 0, 0, h, r, r, color, color2, pattern, top),), r, r, h, r + 0.004)


def _box(name, hx, hy, h, color, color2, pattern, top=None) -> Body:
    part = Part("box", 0, 0, 0, h, hx, hy, color, color2, pattern, top)
    return Body(name, (part,), hx, hy, h, (hx * hx + hy * hy) ** 0.5)


def _bottle(name, r, h, neck, color, color2, pattern, cap) -> Body:
    parts = (
        Part("cyl", 0, 0, 0, h, r, r, color, color2, pattern, color),
        Part("cyl", 0, 0, h, h + neck, r * 0.45, r * 0.45, color, color, "plain"),
        Part("cyl", 0, 0, h + neck, h + neck + 0.012, r * 0.5, r * 0.5, cap, cap, "plain"),
    )
    return Body(name, parts, r, r, h + neck + 0.012, r + 0.004)


def _open_box(name, hx, hy, h, wall, color, color2, pattern) -> Body:
    """A basket or tray: a floor and four walls; things dropped inside rest on the floor."""
    f = 0.008
    parts = (
        Part("box", 0, 0, 0, f, hx, hy, color2, color2, "plain"),
        Part("box", -hx + wall / 2, 0, 0, h, wall / 2, hy, color, color2, pattern),
        Part("box", hx - wall / 2, 0, 0, h, wall / 2, hy, color, color2, pattern),
        Part("box", 0, -hy + wall / 2, 0, h, hx - wall, wall / 2, color, color2, pattern),
        Part("box", 0, hy - wall / 2, 0, h, hx - wall, wall / 2, color, color2, pattern),
    )
    inner = (hx - wall - 0.012, hy - wall - 0.012)
    return Body(name, parts, hx, hy, h, (hx * hx + hy * hy) ** 0.5, False, inner, f, h)


def _mug() -> Body:
    color = (0.15, 0.55, 0.62)
    parts = (
        Part("cyl", 0, 0, 0, 0.07, 0.03, 0.03, color, WHITE, "band", (0.1, 0.3, 0.33)),
        Part("box", 0, 0.036, 0.018, 0.058, 0.006, 0.008, color, color, "plain"),
    )
    return Body("mug", parts, 0.03, 0.03, 0.07, 0.042)


def _plate() -> Body:
    part = Part("cyl", 0, 0, 0, 0.012, 0.065, 0.065, (0.94, 0.94, 0.92), (0.66, 0.68, 0.72), "plate")
    return Body("plate", (part,), 0.065, 0.065, 0.012, 0.068, False, (0.045, 0.045), 0.012, 0.012)


def _catalog() -> dict[str, Body]:
    bodies = [
        _can("alphabet_soup", 0.031, 0.075, (0.85, 0.13, 0.11), WHITE, "band"),
        _box("cream_cheese", 0.036, 0.026, 0.034, (0.2, 0.4, 0.88), WHITE, "stripes"),
        _bottle("salad_dressing", 0.024, 0.09, 0.035, (0.28, 0.66, 0.2), (0.95, 0.93, 0.6), "dots", WHITE),
        _bottle("bbq_sauce", 0.025, 0.085, 0.03, (0.4, 0.19, 0.09), (0.88, 0.72, 0.42), "band", BLACK),
        _bottle("ketchup", 0.021, 0.1, 0.015, (0.75, 0.04, 0.22), (0.75, 0.04, 0.22), "plain", WHITE),
        _can("tomato_sauce", 0.03, 0.062, (0.55, 0.07, 0.07), (0.25, 0.6, 0.22), "band"),
        _box("butter", 0.04, 0.025, 0.03, (0.97, 0.86, 0.28), WHITE, "checker"),
        _box("milk", 0.028, 0.028, 0.11, WHITE, (0.18, 0.33, 0.85), "topband"),
        _box("chocolate_pudding", 0.03, 0.022, 0.042, (0.42, 0.23, 0.1), (0.93, 0.85, 0.7), "dots"),
        _box("orange_juice", 0.028, 0.028, 0.1, (1.0, 0.6, 0.04), WHITE, "vstripes"),
        _can("black_bowl", 0.04, 0.035, (0.2, 0.2, 0.22), (0.07, 0.07, 0.08), "plain", None),
        _plate(),
        _can("ramekin", 0.028, 0.03, (0.93, 0.87, 0.72), (0.75, 0.66, 0.48), "plain", None),
        _box("cookie_box", 0.045, 0.032, 0.03, (0.78, 0.52, 0.2), (0.45, 0.22, 0.1), "stripes"),
        _mug(),
        _bottle("wine_bottle", 0.026, 0.1, 0.045, (0.08, 0.3, 0.14), (0.85, 0.82, 0.7), "band", (0.5, 0.08, 0.14)),
        _open_box("basket", 0.078, 0.062, 0.055, 0.008, (0.7, 0.5, 0.28), (0.5, 0.34, 0.18), "woven"),
        _open_box("tray", 0.082, 0.062, 0.02, 0.008, (0.42, 0.46, 0.56), (0.33, 0.36, 0.44), "plain"),
    ]
    out = {b.name: b for b in bodies}
    # bowls and ramekins are open on top: a dark interior disc on the top face reads as a bowl
    for name in ("black_bowl", "ramekin"):
        b = out[name]
        out[name] = replace(b, parts=(replace(b.parts[0], pattern="bowl", top=None),))
    # the cookie box is a surface a bowl can stand on and be put on
    cb = out["cookie_box"]
    out["cookie_box"] = replace(cb, movable=False, inner=(cb.hx, cb.hy), floor=cb.height, rim=cb.height)
    return out


CATALOG: dict[str, Body] = _catalog()
LIBERO_OBJECTS: tuple[str, ...] = (
    "alphabet_soup", "cream_cheese", "salad_dressing", "bbq_sauce", "ketchup",
    "tomato_sauce", "butter", "milk", "chocolate_pudding", "orange_juice",
)
PHRASES: dict[str, str] = {n: n.replace("_", " ") for n in CATALOG}
PHRASES.update(cream_cheese="cream cheese box", black_bowl="black bowl")
SYNONYMS: dict[str, str] = {  # object phrases for the language perturbation, never used in training
    "alphabet_soup": "can of alphabet soup", "cream_cheese": "box of cream cheese",
    "salad_dressing": "salad dressing bottle", "bbq_sauce": "barbecue sauce", "ketchup": "ketchup bottle",
    "tomato_sauce": "can of tomato sauce", "butter": "stick of butter", "milk": "milk carton",
    "chocolate_pudding": "pudding box", "orange_juice": "carton of orange juice", "black_bowl": "dark bowl",
    "plate": "dish", "ramekin": "small ramekin", "cookie_box": "box of cookies", "mug": "cup",
    "wine_bottle": "bottle of wine", "basket": "wicker basket", "tray": "serving tray",
}

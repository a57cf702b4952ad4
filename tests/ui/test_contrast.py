"""The dashboard's text colours meet WCAG 2.x AA contrast (4.5:1) on their backgrounds (read from app.css)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

CSS = (Path(__file__).resolve().parents[2] / "app" / "ui" / "static" / "app.css").read_text()
VARS = dict(re.findall(r"--([a-z-]+):\s*(#[0-9a-fA-F]{6})", CSS))


def luminance(hex_colour: str) -> float:
    def channel(c: int) -> float:
        v = c / 255
        return v / 12.92 if v <= 0.03928 else ((v + 0.055) / 1.055) ** 2.4
    r, g, b = (int(hex_colour[i:i + 2], 16) for i in (1, 3, 5))
    return 0.2126 * channel(r) + 0.7152 * channel(g) + 0.0722 * channel(b)


def contrast(fg: str, bg: str) -> float:
    hi, lo = sorted((luminance(fg), luminance(bg)), reverse=True)
    return (hi + 0.05) / (lo + 0.05)


@pytest.mark.parametrize("fg,bg", [("ink", "bg"), ("muted", "bg"), ("link", "bg"), ("ok", "ok-bg"),
                                   ("warn", "warn-bg"), ("bad", "bad-bg"), ("exp", "exp-bg"), ("ink", "panel"),
                                   ("warn", "bg")])
def test_text_pairs_meet_aa(fg: str, bg: str) -> None:
    assert contrast(VARS[fg], VARS[bg]) >= 4.5, (fg, bg)


@pytest.mark.parametrize("fg,bg", [("#ffffff", "#13294b"), ("#dde6f3", "#13294b"), ("#ffffff", "#0a4fa0"),
                                   ("#ffffff", "#9b1515"), ("#333333", "#ffffff")])
def test_fixed_pairs_meet_aa(fg: str, bg: str) -> None:
    # header text, primary and danger buttons, chart labels
    assert bg in CSS  # the pair is still the stylesheet's
    assert contrast(fg, bg) >= 4.5

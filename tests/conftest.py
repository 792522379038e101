"""Shared fixtures: the published models on the Droplet and on n = 8 and n = 12 platforms."""

import dataclasses
import shutil

import numpy as np
import pytest

from analysis.models import ModelSet
from analysis.platform import Platform


def models_on(n: int) -> ModelSet:
    """The published models on a regular n-channel platform (n = 6 is the Droplet)."""
    m = ModelSet.published()
    if n == 6:
        return m
    return dataclasses.replace(m, platform=Platform.regular(n))


@pytest.fixture(params=[6, 8, 12], ids=lambda n: f"n{n}")
def models_n(request):
    return models_on(request.param)


@pytest.fixture
def published():
    return ModelSet.published()


def pytest_collection_modifyitems(config, items):
    """Opt-in tests, skipped unless asked for: ``long`` (the 10,000-case fuzz runs: ``-m long``
    or DROPLET_LONG=1) and ``heavy`` (minutes-long workflow checks, which CI runs after the
    README's suite: ``-m heavy`` or DROPLET_HEAVY=1)."""
    import os
    expr = config.getoption("markexpr") or ""
    for mark, env in (("long", "DROPLET_LONG"), ("heavy", "DROPLET_HEAVY")):
        if os.environ.get(env) == "1" or mark in expr:
            continue
        skip = pytest.mark.skip(reason=f"{mark} run: opt in with -m {mark} or {env}=1")
        for item in items:
            if mark in item.keywords:
                item.add_marker(skip)


@pytest.fixture(scope="session")
def extended_world(tmp_path_factory):
    """The default world on the extended console (``[droplet] firmware = "extended"``): its
    ``get_id``, ``sim_clock``, ``rnb_n`` and checksums (the default is the exact 264557f one)."""
    from firmware_sim.world import default_world_path
    text = default_world_path().read_text(encoding="utf-8")
    assert 'firmware = "264557f"' in text
    path = tmp_path_factory.mktemp("worlds") / "droplet-2013-extended.toml"
    path.write_text(text.replace('firmware = "264557f"', 'firmware = "extended"', 1), encoding="utf-8")
    return path


def legends_clear_of_axes(fig) -> list[str]:
    """The legends of ``fig`` (drawn first, on an Agg canvas) that overlap any axes' area:
    a legend placed outside the axes covers no data, whatever the data are."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    FigureCanvasAgg(fig).draw()
    bad = []
    for leg_ax in fig.axes:
        leg = leg_ax.get_legend()
        if leg is None:
            continue
        box = leg.get_window_extent()
        for ax in fig.axes:
            if ax.get_visible() and ax.axison and box.overlaps(ax.get_window_extent()):
                bad.append(f"legend of {leg_ax.get_title()!r} over {ax.get_title()!r}")
    return bad


@pytest.fixture(scope="session")
def cc():
    """The machine's C compiler, for the tests that compile generated firmware C (skipped,
    saying so, when there is none)."""
    exe = shutil.which("cc")
    if exe is None:
        pytest.skip("no C compiler (cc) on this machine: the generated file is not compiled")
    return exe


def brightness_bytes(**entries) -> np.ndarray:
    """The firmware's brightness_matrix[emitter][sensor] bytes with the given entries, each
    named e<emitter>s<sensor> (``brightness_bytes(e0s3=50)``), the rest 0."""
    B = np.zeros((6, 6), np.uint8)
    for k, v in entries.items():
        B[int(k[1]), int(k[3])] = v
    return B

"""Figures a reader can use (issue 9, 8): every line of fig3 is labelled with its
entry, and fig3 and fig4 show the whole run next to a zoom on the transient."""

from types import SimpleNamespace

import matplotlib.pyplot as plt
import numpy as np
import pytest

from jaxadapt import plots


def _result(t1=150.0, settling=4.4, dt=0.05):
    """A synthetic run: decaying angles, estimates that move and settle."""
    t = np.arange(0.0, t1 + dt / 2, dt)
    decay = np.exp(-t / 1.5)[:, None]
    rng = np.random.default_rng(0)
    B = rng.normal(size=(4, 2)) * (1 + 0.01 * (1 - decay[:, :, None]))
    B[:, 0, 0] = 0.0  # a structural zero: not drawn
    G = rng.normal(size=(4, 2)) * (1 + 0.01 * (1 - decay[:, :, None]))
    K = rng.normal(size=(2, 4)) * (1 + 0.01 * (1 - decay[:, :, None]))
    y = np.hstack([0.8 * decay * np.cos(t)[:, None], -0.8 * decay])
    return SimpleNamespace(
        rollout=SimpleNamespace(
            ts=t,
            valid=np.ones(len(t), bool),
            states=SimpleNamespace(observer=SimpleNamespace(B_hat=B, G_hat=G), regulator=SimpleNamespace(K=K)),
        ),
        signals={"y": y, "u": 10 * y},
        summary=SimpleNamespace(settling_time=settling),
    )


@pytest.fixture
def figures(monkeypatch):
    kept = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: kept.append(fig))
    yield kept
    plt.close("all")


def test_fig3_labels_every_entry_and_shows_the_whole_run(figures):
    plots.parameters_gains(_result(), None, "title", "unused.png")
    (fig,) = figures
    axes = np.array(fig.axes).reshape(3, 2)
    for row, n_entries in zip(axes, (7, 8, 8)):
        transient, whole = row
        assert transient.get_xlim() == (0.0, 9.0)  # twice the settling time, rounded up
        assert whole.get_xlim() == (0.0, 150.0)
        labels = [text.get_text() for text in whole.get_legend().get_texts()]
        assert len(labels) == len(set(labels)) == n_entries == len(whole.get_lines()) - 1  # - the zero line
        assert all(label.startswith("[") and "]" in label for label in labels)
    assert axes[0, 1].get_legend().get_texts()[0].get_text().startswith("[1,2]")  # [1,1] is zero throughout


def test_fig4_zooms_on_the_transient_and_keeps_the_whole_run(figures):
    plots.angles(_result(), None, "title", "unused.png")
    (fig,) = figures
    transient, whole = fig.axes
    assert transient.get_xlim() == (0.0, 9.0) and whole.get_xlim() == (0.0, 150.0)
    assert [t.get_text() for t in whole.get_legend().get_texts()] == ["$q_1$", "$q_2$"]


def test_short_run_needs_no_zoom(figures):
    assert plots.transient_window(_result(t1=5.0, settling=2.0), 5.0) is None
    assert plots.transient_window(_result(settling=float("inf")), 150.0) is None
    plots.torques(_result(t1=5.0, settling=2.0), None, "title", "unused.png")
    (fig,) = figures
    assert len(fig.axes) == 1 and fig.axes[0].get_xlim() == (0.0, 5.0)

"""The report's figures kept open for a test to read their artists."""

import pytest

from reports import plots


@pytest.fixture
def figures(monkeypatch):
    """Every figure the report saves, by file name, kept open for reading."""
    saved = {}

    def keep(fig, path, crop=True):
        saved[str(path).rsplit("/", 1)[-1]] = fig
        return path

    monkeypatch.setattr(plots, "save_figure", keep)
    # a report holds more than pyplot's 20 figures; here they stay open on purpose
    monkeypatch.setitem(plots.plt.rcParams, "figure.max_open_warning", 0)
    yield saved
    for fig in saved.values():
        plots.plt.close(fig)

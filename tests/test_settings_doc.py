"""docs/settings.md is generated from DenoiserSettings and must match it."""

from __future__ import annotations

import pytest

from denoiser import settings_doc
from denoiser.settings import DenoiserSettings


def test_every_field_has_a_group():
    names = [name for name, *_ in DenoiserSettings.describe_fields()]
    missing = [n for n in names if n not in settings_doc.GROUPS]
    assert not missing, (f"{', '.join(missing)}: add to denoiser.settings_doc.GROUPS, then run "
                         f"`{settings_doc.REGENERATE}`")
    stale = sorted(set(settings_doc.GROUPS) - set(names))
    assert not stale, f"{', '.join(stale)}: in denoiser.settings_doc.GROUPS but not a DenoiserSettings field"
    unknown = sorted(set(settings_doc.GROUPS.values()) - set(settings_doc.GROUP_TITLES))
    assert not unknown, f"groups without a title in denoiser.settings_doc.GROUP_TITLES: {', '.join(unknown)}"


def test_a_field_without_a_group_is_refused():
    rows = settings_doc.rows() + [settings_doc.Row("new_knob", "float", 1.0, (0.0, 2.0), "A new setting.")]
    with pytest.raises(ValueError, match="new_knob"):
        settings_doc.render(rows)


def test_every_field_is_in_the_doc():
    text = settings_doc.render()
    for name, *_ in DenoiserSettings.describe_fields():
        assert f"| `{name}` |" in text


def test_docs_settings_md_is_current():
    path = settings_doc.DEFAULT_PATH
    assert path.is_file(), f"{path} is missing: run `{settings_doc.REGENERATE}`"
    current = path.read_text(encoding="utf-8")
    assert current == settings_doc.render(), (f"{path} is stale (DenoiserSettings changed): run "
                                              f"`{settings_doc.REGENERATE}` and commit the result")

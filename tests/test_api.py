"""The public API: every exported name exists, and the CLI's cheap commands work."""

import nbpe
from nbpe import cli


def test_exports_exist():
    missing = [name for name in nbpe.__all__ if not hasattr(nbpe, name)]
    assert not missing
    assert len(set(nbpe.__all__)) == len(nbpe.__all__)


def test_cli_objects_lists_builtins(capsys):
    assert cli.main(["objects"]) == 0
    out = capsys.readouterr().out
    for name in nbpe.objects.BUILTIN_OBJECTS:
        assert name in out


def test_exports_are_sorted_public_and_documented():
    assert nbpe.__all__ == sorted(nbpe.__all__)
    assert not [n for n in nbpe.__all__ if n.startswith("_") and n != "__version__"]
    undocumented = [n for n in nbpe.__all__
                    if callable(getattr(nbpe, n)) and not (getattr(nbpe, n).__doc__ or "").strip()]
    assert not undocumented, undocumented
    # What every caller of the loop needs is exported.
    for name in ("Pipeline", "Outcome", "prior_log_odds", "outcome_posteriors", "swept_cells",
                 "make_mjx_rollout", "SweepModel", "pose_spread"):
        assert name in nbpe.__all__, name

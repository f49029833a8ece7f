"""The suite's own xdist layout (tests/conftest.py): every test in one work unit, units contiguous, heavy first."""
import conftest


def test_every_test_has_one_unit_and_units_are_contiguous_heaviest_first(request):
    items = request.session.items
    units = []
    for item in items:
        marks = [m.args[0] for m in item.iter_markers("xdist_group")]
        assert marks == [conftest.unit_of(item)], (item.nodeid, marks)
        if not units or units[-1] != marks[0]:
            assert marks[0] not in units, f"unit {marks[0]} split at {item.nodeid}"  # one block per unit
            units.append(marks[0])
    heavy = [u for u in units if u in conftest.HEAVY]
    assert units[:len(heavy)] == heavy  # the listed units first ...
    assert [conftest.HEAVY[u] for u in heavy] == sorted((conftest.HEAVY[u] for u in heavy), reverse=True)  # ... by weight


def test_modules_sharing_tiny_runs_share_a_unit():
    assert {conftest.GROUPS[m] for m in ("test_generate_hardening", "test_model_cli", "test_model_training")} == \
        {"tiny_runs"}
    assert conftest.unit_of(type("I", (), {"fspath": "/x/tests/test_ray_cluster.py"})()) == "ray"

import pytest

from mvgnerf.data.split import Split, make_split


def test_split_is_ninety_ten_disjoint_and_complete():
    names = [f"img_{i:03d}.png" for i in range(30)]
    s = make_split(names, 0.1, seed=0)
    assert len(s.test) == 3 and len(s.train) == 27
    assert set(s.train).isdisjoint(s.test)
    assert set(s.train) | set(s.test) == set(names)


def test_split_is_seeded_and_independent_of_input_order():
    names = [f"{i}.jpg" for i in range(50)]
    a = make_split(names, 0.1, seed=7)
    b = make_split(list(reversed(names)), 0.1, seed=7)
    c = make_split(names, 0.1, seed=8)
    assert a == b
    assert a.test != c.test


def test_split_roundtrips_and_keeps_one_test_view_for_small_sets():
    s = make_split(["a", "b", "c"], 0.1, seed=0)
    assert len(s.test) == 1
    assert Split.from_dict(s.to_dict()) == s
    with pytest.raises(ValueError):
        make_split(["a", "a"], 0.1)

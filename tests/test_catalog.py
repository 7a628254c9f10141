"""The bundled Hipparcos 2 catalog: I/311 values, the cache, stars.csv entries."""

import warnings

import numpy as np
import pytest

from factorgraph_cal.sky import catalog as cat_mod


@pytest.fixture(scope="module")
def hip():
    return cat_mod.load_hipparcos()


def test_sirius_has_the_i311_values(hip):
    """HIP 32349 as printed in ESA I/311 hip2.dat (van Leeuwen 2007)."""
    i = hip.index_of(["HIP 32349"])[0]
    assert hip.ra_rad[i] == 1.7678185359
    assert hip.dec_rad[i] == -0.2916993748
    assert hip.parallax_mas[i] == 379.21
    assert hip.pmra_mas_per_yr[i] == -546.01
    assert hip.pmdec_mas_per_yr[i] == -1223.07
    assert hip.epoch_jyear[i] == 1991.25
    assert hip.mag[i] == -1.0876  # Hp


def test_catalog_size_and_ids(hip):
    assert len(hip) == 117955  # the I/311 entry count
    assert "HIP 1" in hip and "HIP 120404" in hip
    assert "HIP 999999" not in hip
    # canonical forms of the same id
    assert hip.index_of(["HIP32349", "HIP 032349", " HIP 32349 "]).tolist() == [hip.index_of(["HIP 32349"])[0]] * 3
    assert hip.index_of(["HIP 0"]).tolist() == [-1]


def test_magnitude_cut(hip):
    bright = hip.brighter_than(3.0)
    assert 150 < len(bright) < 250  # about 170 stars with Hp ≤ 3 in the sky
    assert np.all(bright.mag <= 3.0)
    assert "HIP 32349" in bright


def test_cache_is_written_then_used(tmp_path):
    cat_mod.load_hipparcos.cache_clear()
    first = cat_mod.load_hipparcos(cache_dir=str(tmp_path))
    cache = tmp_path / "hip2.npz"
    assert cache.is_file()
    stamp = cache.stat().st_mtime_ns
    cat_mod.load_hipparcos.cache_clear()
    second = cat_mod.load_hipparcos(cache_dir=str(tmp_path))
    assert cache.stat().st_mtime_ns == stamp  # read, not rewritten
    np.testing.assert_array_equal(first.ra_rad, second.ra_rad)
    np.testing.assert_array_equal(first.mag, second.mag)
    assert first.star_id == second.star_id
    # parsing the text directly gives the same numbers as the cache
    direct = cat_mod.parse_hip2(cat_mod.hip2_path())
    np.testing.assert_array_equal(direct["pmdec_mas_per_yr"], second.pmdec_mas_per_yr)


def test_corrupt_cache_is_rebuilt(tmp_path):
    (tmp_path / "hip2.npz").write_bytes(b"garbage")
    cat_mod.load_hipparcos.cache_clear()
    c = cat_mod.load_hipparcos(cache_dir=str(tmp_path))
    assert len(c) == 117955
    with np.load(tmp_path / "hip2.npz") as npz:
        assert "ra_rad" in npz


def test_cache_in_a_file_path_warns_and_still_loads(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    cat_mod.load_hipparcos.cache_clear()
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        c = cat_mod.load_hipparcos(cache_dir=str(blocker / "sub"))
    assert len(c) == 117955
    assert any("cache not written" in str(w.message) for w in record)


def test_with_entries_overrides_and_appends(hip):
    extra = cat_mod.Catalog(("HIP 32349", "X-1"), [0.1, 0.2], [0.3, 0.4], [1, 2], [3, 4], [5, 6], [0, 0],
                            [2016.0, 2016.0], [-1.46, 12.0], source="test")
    merged = hip.with_entries(extra)
    assert len(merged) == len(hip) + 1
    i = merged.index_of(["HIP 32349", "X-1"])
    assert merged.ra_rad[i[0]] == 0.1 and merged.epoch_jyear[i[0]] == 2016.0
    assert merged.mag[i[1]] == 12.0

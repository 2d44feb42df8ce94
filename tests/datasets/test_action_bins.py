"""Binning float actions per dimension: grid, nearest bin, round trips and the binning error, by hand."""

import jax.numpy as jnp
import numpy as np
import pytest

from rbve.datasets import action_bins as B
from rbve.errors import ConfigError


def test_grid_and_nearest_bins_by_hand():
  values = B.bin_values([-1.0, 0.0], [1.0, 2.0], 3)
  np.testing.assert_array_equal(values, [[-1.0, 0.0, 1.0], [0.0, 1.0, 2.0]])
  a = np.array([[0.4, 1.6], [-0.5, 0.5], [-7.0, 9.0]], np.float32)  # row 1: ties go to the lower bin
  np.testing.assert_array_equal(B.nearest_bins(a, values), [[1, 2], [0, 0], [0, 2]])
  np.testing.assert_array_equal(B.bin_actions([[1, 2], [0, 0]], values), [[0.0, 2.0], [-1.0, 0.0]])
  with pytest.raises(ConfigError, match="expected an integer >= 2"):
    B.bin_values([-1.0], [1.0], 1)


@pytest.mark.parametrize("k", [2, 3, 5, 11])
def test_round_trips_numpy_and_jax_agree(k):
  values = B.bin_values([-1.0, -2.0, 0.0], [1.0, 2.0, 0.5], k)
  index = np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.int32)
  grid = B.bin_actions(index, values)
  np.testing.assert_array_equal(B.nearest_bins(grid, values), index)  # bins -> actions -> bins
  np.testing.assert_array_equal(B.bin_actions(B.nearest_bins(grid, values), values), grid)
  rng = np.random.default_rng(k)
  a = rng.uniform([-1, -2, 0], [1, 2, 0.5], (64, 3)).astype(np.float32)
  jv = B.bin_values(jnp.array([-1.0, -2.0, 0.0]), jnp.array([1.0, 2.0, 0.5]), k, jnp)
  np.testing.assert_array_equal(np.asarray(B.nearest_bins(jnp.asarray(a), jv, jnp)), B.nearest_bins(a, values))
  err = B.binning_error(a, values)
  half_spacing = np.array([2.0, 4.0, 0.5]) / (2 * (k - 1))
  assert (err["max_abs_per_dim"] <= half_spacing + 1e-6).all()
  assert err["max_abs"] == pytest.approx(float(np.max(err["max_abs_per_dim"])))


def test_binning_error_by_hand():
  values = B.bin_values([-1.0], [1.0], 3)
  err = B.binning_error(np.array([[0.4], [-0.9]], np.float32), values)
  assert float(err["mean_abs"]) == pytest.approx(0.25, abs=1e-6)
  assert float(err["rms"]) == pytest.approx(np.sqrt((0.16 + 0.01) / 2), abs=1e-6)
  assert float(err["max_abs"]) == pytest.approx(0.4, abs=1e-6)

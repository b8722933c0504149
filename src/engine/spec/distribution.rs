//! Validation of the `map_distribution` field.

use super::{MapDistributionSpec, SpecError, err};
use crate::engine::distribution::{MAX_HELD_OUT_MAPS, MAX_TRAINING_MAPS, MapDistribution};
use crate::engine::generate::{Bombarded, MAX_GENERATED_SIDE};

fn range(field: &str, v: usize, lo: usize, hi: usize) -> Result<usize, SpecError> {
    if v < lo || v > hi {
        return Err(err(&format!("map_distribution.{field}"), v, format!("must be between {lo} and {hi}")));
    }
    Ok(v)
}

impl MapDistributionSpec {
    /// Checks every field and fills in the defaults; refuses a distribution
    /// with too few distinct maps to hold its held-out set unseen.
    pub(super) fn resolve(&self) -> Result<MapDistribution, SpecError> {
        let side = |name: &str, v: Option<usize>| -> Result<usize, SpecError> {
            let v = v.ok_or_else(|| err(&format!("map_distribution.{name}"), "", "is required"))?;
            range(name, v, 2, MAX_GENERATED_SIDE)
        };
        let (width, height) = (side("width", self.width)?, side("height", self.height)?);
        let blobs = self.blobs.map(|b| range("blobs", b, 1, 200)).transpose()?;
        let radius = self.blob_radius.map(|r| range("blob_radius", r, 1, 16)).transpose()?;
        let g = Bombarded::with_defaults(width, height, blobs, radius, self.seed);
        let distribution = MapDistribution {
            width,
            height,
            blobs: g.blobs,
            blob_radius: g.blob_radius,
            seed: g.seed,
            training_maps: range("training_maps", self.training_maps.unwrap_or(256), 1, MAX_TRAINING_MAPS)?,
            held_out_maps: range("held_out_maps", self.held_out_maps.unwrap_or(100), 0, MAX_HELD_OUT_MAPS)?,
            held_out_episodes: range("held_out_episodes", self.held_out_episodes.unwrap_or(100), 1, 10_000)?,
        };
        if let Err(found) = distribution.check_held_out() {
            return Err(err(
                "map_distribution.held_out_maps",
                distribution.held_out_maps,
                format!(
                    "this distribution gave only {found} distinct maps besides its training maps; ask for fewer held-out or training maps, or a larger grid"
                ),
            ));
        }
        Ok(distribution)
    }
}

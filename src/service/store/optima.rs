//! The optima cache: each map's exact optima, computed once by whichever
//! worker needs them first and read by every later run, on any node.

use sqlx::Row;

use super::Store;
use crate::engine::experiment::Optima;
use crate::service::clock::now_rfc3339;
use crate::service::error::Result;

impl Store {
    /// The optima stored under `key` (`engine::experiment::optima_key`).
    pub async fn map_optima(&self, key: &str) -> Result<Option<Optima>> {
        let row = sqlx::query("SELECT single, two, single_lower_bound FROM map_optima WHERE map_key = $1")
            .bind(key)
            .fetch_optional(&self.reader)
            .await?;
        let Some(row) = row else { return Ok(None) };
        Ok(Some(Optima {
            single: row.try_get("single")?,
            two: row.try_get("two")?,
            single_lower_bound: row.try_get("single_lower_bound")?,
        }))
    }

    /// Keeps `optima` under `key`; a row already there (another worker's,
    /// computed from the same map) stays.
    pub async fn save_map_optima(&self, key: &str, optima: &Optima) -> Result<()> {
        self.write("save map optima", async |c| {
            sqlx::query(
                "INSERT INTO map_optima (map_key, single, two, single_lower_bound, computed_at) \
                 VALUES ($1, $2, $3, $4, $5) ON CONFLICT (map_key) DO NOTHING",
            )
            .bind(key)
            .bind(optima.single)
            .bind(optima.two)
            .bind(optima.single_lower_bound)
            .bind(now_rfc3339())
            .execute(&mut *c)
            .await?;
            Ok(())
        })
        .await
    }
}

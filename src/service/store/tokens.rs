//! Access tokens: created, listed and revoked by the CLI against the
//! database; looked up by the sha256 of their secret on every request.

use sqlx::Row;

use super::{Store, internal, sha256_hex};
use crate::service::auth::{Role, TokenRow};
use crate::service::clock::now_rfc3339;
use crate::service::error::{Result, ServiceError};

const COLUMNS: &str = "id, name, role, channels_json, created_at, revoked_at";

fn token_row(row: &sqlx::any::AnyRow) -> Result<TokenRow> {
    let role: String = row.try_get("role")?;
    let channels: String = row.try_get("channels_json")?;
    Ok(TokenRow {
        id: row.try_get("id")?,
        name: row.try_get("name")?,
        role: Role::parse(&role).ok_or_else(|| internal(anyhow::anyhow!("stored role {role:?}")))?,
        channels: serde_json::from_str(&channels).map_err(internal)?,
        created_at: row.try_get("created_at")?,
        revoked_at: row.try_get("revoked_at")?,
    })
}

impl Store {
    /// Stores a new token for `secret` (whose sha256 alone is kept).
    pub async fn create_token(&self, secret: &str, name: &str, role: Role, channels: &[String]) -> Result<TokenRow> {
        let id = format!("tok_{}", &sha256_hex(format!("id:{secret}").as_bytes())[..16]);
        let channels_json = serde_json::to_string(channels).map_err(internal)?;
        self.write("create token", async |c| {
            if role == Role::Robot {
                // A client certificate's common name picks the robot: two
                // live robots of one name would make that ambiguous.
                let taken: Option<i64> = sqlx::query_scalar(
                    "SELECT 1 FROM tokens WHERE name = $1 AND role = 'robot' AND revoked_at IS NULL",
                )
                .bind(name)
                .fetch_optional(&mut *c)
                .await?;
                if taken.is_some() {
                    return Err(ServiceError::FailedPrecondition(format!(
                        "a live robot token is already named {name:?}; revoke it first or choose another name"
                    )));
                }
            }
            sqlx::query(
                "INSERT INTO tokens (id, name, role, channels_json, secret_sha256, created_at) VALUES ($1, $2, $3, $4, $5, $6)",
            )
            .bind(&id)
            .bind(name)
            .bind(role.as_str())
            .bind(&channels_json)
            .bind(sha256_hex(secret.as_bytes()))
            .bind(now_rfc3339())
            .execute(&mut *c)
            .await?;
            let details = serde_json::json!({"id": id, "name": name, "role": role.as_str(), "channels": channels});
            super::channels::audit(c, "cli", "token_create", None, &details).await
        })
        .await?;
        self.token_by_id(&id).await
    }

    pub async fn token_by_id(&self, id: &str) -> Result<TokenRow> {
        let row = sqlx::query(&format!("SELECT {COLUMNS} FROM tokens WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.reader)
            .await?
            .ok_or_else(|| ServiceError::NotFound { what: "token", id: id.to_string() })?;
        token_row(&row)
    }

    /// The live (not revoked) token whose secret is `secret`, if any.
    pub async fn token_by_secret(&self, secret: &str) -> Result<Option<TokenRow>> {
        let row = sqlx::query(&format!("SELECT {COLUMNS} FROM tokens WHERE secret_sha256 = $1 AND revoked_at IS NULL"))
            .bind(sha256_hex(secret.as_bytes()))
            .fetch_optional(&self.reader)
            .await?;
        row.as_ref().map(token_row).transpose()
    }

    /// The live robot token named `name` (a client certificate's common
    /// name stands for it; creation keeps live robot names unique).
    pub async fn robot_token_by_name(&self, name: &str) -> Result<Option<TokenRow>> {
        let row = sqlx::query(&format!(
            "SELECT {COLUMNS} FROM tokens WHERE name = $1 AND role = 'robot' AND revoked_at IS NULL ORDER BY created_at DESC LIMIT 1"
        ))
        .bind(name)
        .fetch_optional(&self.reader)
        .await?;
        row.as_ref().map(token_row).transpose()
    }

    pub async fn list_tokens(&self) -> Result<Vec<TokenRow>> {
        let rows = sqlx::query(&format!("SELECT {COLUMNS} FROM tokens ORDER BY created_at, id"))
            .fetch_all(&self.reader)
            .await?;
        rows.iter().map(token_row).collect()
    }

    /// Whether any live admin token exists (start-up advice when none does).
    pub async fn has_admin_token(&self) -> Result<bool> {
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM tokens WHERE role = 'admin' AND revoked_at IS NULL")
            .fetch_one(&self.reader)
            .await?;
        Ok(n > 0)
    }

    pub async fn revoke_token(&self, id: &str) -> Result<TokenRow> {
        self.write("revoke token", async |c| {
            let done = sqlx::query("UPDATE tokens SET revoked_at = $1 WHERE id = $2 AND revoked_at IS NULL")
                .bind(now_rfc3339())
                .bind(id)
                .execute(&mut *c)
                .await?;
            if done.rows_affected() == 0 {
                let exists: Option<i64> =
                    sqlx::query_scalar("SELECT 1 FROM tokens WHERE id = $1").bind(id).fetch_optional(&mut *c).await?;
                return Err(match exists {
                    Some(_) => ServiceError::FailedPrecondition(format!("token {id} is already revoked")),
                    None => ServiceError::NotFound { what: "token", id: id.to_string() },
                });
            }
            super::channels::audit(c, "cli", "token_revoke", None, &serde_json::json!({"id": id})).await
        })
        .await?;
        self.token_by_id(id).await
    }
}

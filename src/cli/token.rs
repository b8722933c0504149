//! `sweep token create|list|revoke`: access tokens, managed against the
//! server's database (the file, or the one a running server uses: SQLite
//! lets both write).

use anyhow::{Context, Result, bail};
use clap::Subcommand;

use crate::service::auth::{Role, new_secret};
use crate::service::store::Store;

#[derive(Subcommand, Debug)]
pub enum TokenCommand {
    /// Create a token and print its secret (shown this once).
    Create {
        /// The server's database.
        #[arg(long, env = "SWEEP_DB", default_value = "sweep.db")]
        db: String,
        /// admin, operator, viewer or robot.
        #[arg(long, env = "SWEEP_TOKEN_ROLE")]
        role: String,
        /// Limit a robot or operator to this channel (repeat for more;
        /// none = all channels).
        #[arg(long = "channel", env = "SWEEP_TOKEN_CHANNELS", value_delimiter = ',')]
        channels: Vec<String>,
        /// A label; for a robot also the common name of its TLS client
        /// certificate under mutual TLS.
        #[arg(long, env = "SWEEP_TOKEN_NAME")]
        name: Option<String>,
        /// Print exactly one JSON document on stdout instead of text.
        #[arg(long, env = "SWEEP_JSON", value_parser = clap::builder::BoolishValueParser::new())]
        json: bool,
    },
    /// List tokens (never their secrets).
    List {
        /// The database: a SQLite file path or a postgres:// URL.
        #[arg(long, env = "SWEEP_DB", default_value = "sweep.db")]
        db: String,
        /// Print exactly one JSON document on stdout instead of text.
        #[arg(long, env = "SWEEP_JSON", value_parser = clap::builder::BoolishValueParser::new())]
        json: bool,
    },
    /// Revoke a token by id; servers refuse it within about a second.
    Revoke {
        /// The token's id (from `sweep token list`), not the secret.
        id: String,
        /// The database: a SQLite file path or a postgres:// URL.
        #[arg(long, env = "SWEEP_DB", default_value = "sweep.db")]
        db: String,
        /// Print exactly one JSON document on stdout instead of text.
        #[arg(long, env = "SWEEP_JSON", value_parser = clap::builder::BoolishValueParser::new())]
        json: bool,
    },
}

fn valid_name(name: &str) -> bool {
    !name.is_empty() && name.len() <= 100 && name.chars().all(|c| c.is_ascii_graphic())
}

pub fn run(command: TokenCommand) -> Result<()> {
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    runtime.block_on(async {
        match command {
            TokenCommand::Create { db, role, channels, name, json } => {
                let role = Role::parse(&role)
                    .with_context(|| format!("--role {role:?}: must be admin, operator, viewer or robot"))?;
                if !channels.is_empty() && !matches!(role, Role::Robot | Role::Operator) {
                    bail!("--channel: only robot and operator tokens are limited to channels ({role} sees all)");
                }
                if let Some(bad) = channels.iter().find(|c| !crate::service::app::valid_channel(c)) {
                    bail!("--channel {bad:?}: must be 1-100 letters, digits, '-', '_' or '.', and not \"latest\"");
                }
                if role == Role::Robot && name.is_none() {
                    bail!("--name: a robot token needs a name of its own (its TLS client certificate's common name under mutual TLS)");
                }
                let name = name.unwrap_or_else(|| role.as_str().to_string());
                if !valid_name(&name) {
                    bail!("--name {name:?}: must be 1-100 printable characters without spaces");
                }
                let store = Store::open(&db).await?;
                let secret = new_secret()?;
                let row = store.create_token(&secret, &name, role, &channels).await?;
                if json {
                    let doc = serde_json::json!({
                        "id": row.id, "token": secret, "role": row.role, "channels": row.channels, "name": row.name,
                    });
                    println!("{}", serde_json::to_string_pretty(&doc)?);
                } else {
                    println!("{secret}");
                    eprintln!(
                        "token {} ({}, {}{}) created; the secret above is shown only now",
                        row.id,
                        row.name,
                        row.role,
                        if row.channels.is_empty() {
                            String::new()
                        } else {
                            format!(", channels {}", row.channels.join(","))
                        }
                    );
                }
            }
            TokenCommand::List { db, json } => {
                let tokens = Store::open(&db).await?.list_tokens().await?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "tokens": tokens }))?);
                } else {
                    for t in &tokens {
                        println!(
                            "{}  {:<8} {:<20} {:<24} created {}{}",
                            t.id,
                            t.role.as_str(),
                            t.name,
                            if t.channels.is_empty() { "all channels".to_string() } else { t.channels.join(",") },
                            t.created_at,
                            t.revoked_at.as_ref().map_or(String::new(), |r| format!("  REVOKED {r}"))
                        );
                    }
                }
            }
            TokenCommand::Revoke { id, db, json } => {
                let row = Store::open(&db).await?.revoke_token(&id).await?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&row)?);
                } else {
                    println!("revoked {} ({}, {})", row.id, row.name, row.role);
                }
            }
        }
        Ok(())
    })
}

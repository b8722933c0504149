//! `sweep db copy`: moves a store to another backend (SQLite to PostgreSQL
//! to grow past one machine, or back for a backup).

use anyhow::{Context, Result};
use clap::Subcommand;

use crate::service::store::{Store, redact_url};

#[derive(Subcommand, Debug)]
pub enum DbCommand {
    /// Copy everything (experiments, runs, checkpoints, curves, policies,
    /// tokens, signing keys, channels, audit) into a new, empty database,
    /// then check row counts and checksums on both sides. Stop the servers
    /// on the source first: what they write after the snapshot is not copied.
    Copy {
        /// The database to read: a SQLite path or a postgres:// URL.
        #[arg(long, env = "SWEEP_COPY_FROM")]
        from: String,
        /// The database to fill (created and migrated; must be empty).
        #[arg(long, env = "SWEEP_COPY_TO")]
        to: String,
        /// Print exactly one JSON document on stdout instead of text.
        #[arg(long, env = "SWEEP_JSON", value_parser = clap::builder::BoolishValueParser::new())]
        json: bool,
    },
}

pub fn run(what: DbCommand) -> Result<()> {
    let DbCommand::Copy { from, to, json } = what;
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let report = runtime.block_on(async {
        let source = Store::open_bare(&from).await.with_context(|| format!("opening {}", redact_url(&from)))?;
        let dest = Store::open_bare(&to).await.with_context(|| format!("opening {}", redact_url(&to)))?;
        source.copy_into(&dest).await.map_err(anyhow::Error::from)
    })?;
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({ "from": redact_url(&from), "to": redact_url(&to), "tables": report })
            )?
        );
    } else {
        println!("copied {} -> {} (counts and checksums verified)", redact_url(&from), redact_url(&to));
        for t in &report {
            println!("  {:<14} {:>9} rows  sha256 {}", t.table, t.rows, &t.sha256[..16]);
        }
    }
    Ok(())
}

//! `sweep db copy`: every table from one store into an empty other one
//! (SQLite to PostgreSQL to move up, or back for a backup), in one
//! transaction on each side, then verified: row counts and a checksum of
//! every table's contents, read back from both.

use serde::Serialize;
use sha2::{Digest, Sha256};
use sqlx::any::AnyRow;
use sqlx::{AnyConnection, Row};

use super::{Backend, Db, Store};
use crate::service::error::{Result, ServiceError};

#[derive(Clone, Copy)]
enum Kind {
    Text,
    Int,
    Real,
    Bytes,
}

struct Table {
    name: &'static str,
    order_by: &'static str,
    columns: &'static [(&'static str, Kind)],
}

use Kind::{Bytes, Int, Real, Text};

/// In foreign-key order. Every column of every table (store_probe aside).
const TABLES: &[Table] = &[
    Table {
        name: "sweeps",
        order_by: "id",
        columns: &[
            ("id", Text),
            ("name", Text),
            ("spec_json", Text),
            ("created_at", Text),
            ("idempotency_key", Text),
            ("request_sha256", Text),
        ],
    },
    Table {
        name: "experiments",
        order_by: "seq",
        columns: &[
            ("id", Text),
            ("seq", Int),
            ("name", Text),
            ("spec_json", Text),
            ("policy_channel", Text),
            ("priority", Int),
            ("state", Text),
            ("runs_total", Int),
            ("updates_max", Int),
            ("error", Text),
            ("summary_json", Text),
            ("evaluation_json", Text),
            ("created_at", Text),
            ("updated_at", Text),
            ("sweep_id", Text),
            ("idempotency_key", Text),
            ("request_sha256", Text),
        ],
    },
    Table {
        name: "runs",
        order_by: "experiment_id, run_index",
        columns: &[
            ("experiment_id", Text),
            ("run_index", Int),
            ("priority", Int),
            ("seq", Int),
            ("state", Text),
            ("lock_by", Text),
            ("lock_until", Int),
            ("attempts", Int),
            ("updates_done", Int),
            ("outcome_json", Text),
            ("theta", Bytes),
            ("error", Text),
            ("failures", Int),
            ("claimed_updates", Int),
            ("train_ms", Int),
        ],
    },
    Table {
        name: "checkpoints",
        order_by: "experiment_id, run_index, updates",
        columns: &[
            ("experiment_id", Text),
            ("run_index", Int),
            ("updates", Int),
            ("state", Bytes),
            ("sha256", Text),
            ("is_final", Int),
            ("created_at", Text),
        ],
    },
    Table {
        name: "curve_points",
        order_by: "experiment_id, run_index, update_index",
        columns: &[
            ("experiment_id", Text),
            ("run_index", Int),
            ("update_index", Int),
            ("mean_steps", Real),
            ("mean_reward", Real),
            ("gradient_norm_sq", Real),
            ("steps_during_learning", Int),
            ("step_size", Real),
        ],
    },
    Table {
        name: "policies",
        order_by: "channel, version",
        columns: &[
            ("channel", Text),
            ("version", Int),
            ("experiment_id", Text),
            ("run_index", Int),
            ("theta", Bytes),
            ("sha256", Text),
            ("spec_json", Text),
            ("created_at", Text),
            ("signature", Bytes),
            ("key_id", Text),
            ("eval_mean_steps", Real),
        ],
    },
    Table {
        name: "tokens",
        order_by: "id",
        columns: &[
            ("id", Text),
            ("name", Text),
            ("role", Text),
            ("channels_json", Text),
            ("secret_sha256", Text),
            ("created_at", Text),
            ("revoked_at", Text),
        ],
    },
    Table {
        name: "map_optima",
        order_by: "map_key",
        columns: &[
            ("map_key", Text),
            ("single", Real),
            ("two", Real),
            ("single_lower_bound", Real),
            ("computed_at", Text),
        ],
    },
    Table {
        name: "signing_keys",
        order_by: "seq",
        columns: &[("key_id", Text), ("seq", Int), ("public_key", Bytes), ("secret_key", Bytes), ("created_at", Text)],
    },
    Table {
        name: "channels",
        order_by: "channel",
        columns: &[
            ("channel", Text),
            ("rule", Text),
            ("current_version", Int),
            ("pinned_version", Int),
            ("changed_seq", Int),
            ("updated_at", Text),
        ],
    },
    Table {
        name: "audit",
        order_by: "id",
        columns: &[
            ("id", Int),
            ("at", Text),
            ("actor", Text),
            ("action", Text),
            ("channel", Text),
            ("details_json", Text),
        ],
    },
];

/// One value, whatever its column's type.
#[derive(Clone, Debug, PartialEq)]
enum Value {
    Null,
    Text(String),
    Int(i64),
    Real(f64),
    Bytes(Vec<u8>),
}

/// What was copied and how it checked.
#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
pub struct TableReport {
    pub table: &'static str,
    pub rows: u64,
    /// sha256 over the table's rows in key order, equal on both sides.
    pub sha256: String,
}

fn read_value(row: &AnyRow, i: usize, kind: Kind) -> Result<Value> {
    Ok(match kind {
        Text => row.try_get::<Option<String>, _>(i)?.map_or(Value::Null, Value::Text),
        Int => row.try_get::<Option<i64>, _>(i)?.map_or(Value::Null, Value::Int),
        Real => row.try_get::<Option<f64>, _>(i)?.map_or(Value::Null, Value::Real),
        Bytes => row.try_get::<Option<Vec<u8>>, _>(i)?.map_or(Value::Null, Value::Bytes),
    })
}

/// A table's rows, in key order.
async fn read_table(c: &mut AnyConnection, table: &Table) -> Result<Vec<Vec<Value>>> {
    let names: Vec<&str> = table.columns.iter().map(|(n, _)| *n).collect();
    let sql = format!("SELECT {} FROM {} ORDER BY {}", names.join(", "), table.name, table.order_by);
    let rows = sqlx::query(&sql).fetch_all(&mut *c).await.db("copy: read a table")?;
    rows.iter()
        .map(|r| table.columns.iter().enumerate().map(|(i, (_, kind))| read_value(r, i, *kind)).collect())
        .collect()
}

/// A digest of the values with their types; reals by their bits.
fn checksum(rows: &[Vec<Value>]) -> String {
    let mut h = Sha256::new();
    for row in rows {
        for v in row {
            match v {
                Value::Null => h.update([0]),
                Value::Text(s) => {
                    h.update([1]);
                    h.update((s.len() as u64).to_le_bytes());
                    h.update(s.as_bytes());
                }
                Value::Int(n) => {
                    h.update([2]);
                    h.update(n.to_le_bytes());
                }
                Value::Real(x) => {
                    h.update([3]);
                    h.update(x.to_bits().to_le_bytes());
                }
                Value::Bytes(b) => {
                    h.update([4]);
                    h.update((b.len() as u64).to_le_bytes());
                    h.update(b);
                }
            }
        }
        h.update([0xff]);
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

async fn begin_snapshot(store: &Store, c: &mut AnyConnection) -> Result<()> {
    let begin = match store.backend {
        Backend::Sqlite => "BEGIN",
        Backend::Postgres => "BEGIN ISOLATION LEVEL REPEATABLE READ",
    };
    sqlx::query(begin).execute(&mut *c).await.db("copy: begin")?;
    Ok(())
}

/// Every table of `store` as of one snapshot: (rows by table, report).
async fn snapshot(store: &Store) -> Result<(Vec<Vec<Vec<Value>>>, Vec<TableReport>)> {
    let mut c = store.reader.acquire().await.db("copy: connect")?;
    begin_snapshot(store, &mut c).await?;
    let mut all = Vec::new();
    let mut report = Vec::new();
    for table in TABLES {
        let rows = read_table(&mut c, table).await?;
        report.push(TableReport { table: table.name, rows: rows.len() as u64, sha256: checksum(&rows) });
        all.push(rows);
    }
    sqlx::query("COMMIT").execute(&mut *c).await.db("copy: end")?;
    Ok((all, report))
}

impl Store {
    /// Copies every table into `dest`, which must hold nothing yet, in one
    /// transaction; then reads both back and compares counts and checksums.
    pub async fn copy_into(&self, dest: &Store) -> Result<Vec<TableReport>> {
        let (tables, source_report) = snapshot(self).await?;
        dest.write("copy the database", async |c| {
            for table in TABLES {
                let n: i64 = sqlx::query_scalar(&format!("SELECT COUNT(*) FROM {}", table.name))
                    .fetch_one(&mut *c)
                    .await
                    .db("copy: count")?;
                if n > 0 {
                    return Err(ServiceError::FailedPrecondition(format!(
                        "the destination is not empty: its {} table has {n} rows; copy into a new database",
                        table.name
                    )));
                }
            }
            for (table, rows) in TABLES.iter().zip(&tables) {
                let names: Vec<&str> = table.columns.iter().map(|(n, _)| *n).collect();
                let marks: Vec<String> = (1..=names.len()).map(|i| format!("${i}")).collect();
                let sql = format!("INSERT INTO {} ({}) VALUES ({})", table.name, names.join(", "), marks.join(", "));
                for row in rows {
                    let mut q = sqlx::query(&sql);
                    for (v, (_, kind)) in row.iter().zip(table.columns) {
                        q = match (v, kind) {
                            (Value::Null, Text) => q.bind(None::<String>),
                            (Value::Null, Int) => q.bind(None::<i64>),
                            (Value::Null, Real) => q.bind(None::<f64>),
                            (Value::Null, Bytes) => q.bind(None::<Vec<u8>>),
                            (Value::Text(s), _) => q.bind(s.clone()),
                            (Value::Int(n), _) => q.bind(*n),
                            (Value::Real(x), _) => q.bind(*x),
                            (Value::Bytes(b), _) => q.bind(b.clone()),
                        };
                    }
                    q.execute(&mut *c).await.db("copy: insert")?;
                }
            }
            if dest.backend == Backend::Postgres {
                // Audit ids were copied as they were: new ones continue after them.
                sqlx::query("SELECT setval(pg_get_serial_sequence('audit', 'id'), COALESCE((SELECT MAX(id) FROM audit), 0) + 1, false)")
                    .execute(&mut *c)
                    .await
                    .db("copy: audit sequence")?;
            }
            Ok(())
        })
        .await?;
        let (_, dest_report) = snapshot(dest).await?;
        if dest_report != source_report {
            let differ: Vec<&str> =
                source_report.iter().zip(&dest_report).filter(|(a, b)| a != b).map(|(a, _)| a.table).collect();
            return Err(ServiceError::Internal(anyhow::anyhow!(
                "the copy does not match its source in table(s) {}; the destination holds the copy for inspection",
                differ.join(", ")
            )));
        }
        Ok(source_report)
    }
}

//! The run registry, reached only through [`Registry`]: one SQLite file beside the store (the
//! embedded default) or a PostgreSQL database shared by runners on many machines.
//!
//! Both back ends hold the same schema (`docs/registry.md`) and run the same statements through
//! sqlx's `Any` driver; what differs is confined to `Backend`: the DDL of the migrations, where
//! the schema version lives (`PRAGMA user_version` in SQLite, as cargo's `util/sqlite.rs` does;
//! a one-row table in PostgreSQL) and how a write transaction takes the registry's one write
//! lock. Every read-then-write transaction takes that lock first (`BEGIN IMMEDIATE` in SQLite, a
//! transaction-scoped advisory lock in PostgreSQL), so that runners serialise instead of failing
//! half-way through: a claim reads and writes under one lock, which is what makes it
//! exactly-once per key on either back end.

use std::collections::{HashMap, HashSet};
use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Serialize;
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::AnyConnection;
use sqlx::{AnyPool, AssertSqlSafe, Executor, Row};

use crate::hash::{ContentHash, FileStamp};
use crate::{now_ms, StoreError};

/// Append-only: a released migration is never edited, a change is a new entry. Entry `i` of
/// both lists makes schema version `i + 1`; the lists stay the same length.
const SQLITE_MIGRATIONS: &[&str] = &[
    include_str!("../migrations/0001_registry.sql"),
    include_str!("../migrations/0002_execution_reason.sql"),
    include_str!("../migrations/0003_experiment_overrides.sql"),
    include_str!("../migrations/0004_batch_jobs.sql"),
];
const POSTGRES_MIGRATIONS: &[&str] = &[
    include_str!("../migrations/postgres/0001_registry.sql"),
    // Portable statements: the same file serves both.
    include_str!("../migrations/0002_execution_reason.sql"),
    include_str!("../migrations/0003_experiment_overrides.sql"),
    include_str!("../migrations/0004_batch_jobs.sql"),
];

/// How long a statement waits for another runner's write before failing with "database is
/// locked" (SQLite), and the lock timeout of a PostgreSQL session.
pub const BUSY_TIMEOUT: Duration = Duration::from_secs(60);

/// How many rows one batched insert carries (SQLite allows 32,766 bound parameters per
/// statement, PostgreSQL 65,535).
const ROWS_PER_INSERT: usize = 200;

/// The key of the advisory lock every PostgreSQL write transaction takes: the registry's one
/// write lock ("xslider" in ASCII).
const POSTGRES_WRITE_LOCK: i64 = 0x78_736c_6964_6572;

/// Which database a [`Registry`] talks to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Backend {
    Sqlite,
    Postgres,
}

/// Where the registry lives. Its `Display` and `Debug` never show a password.
#[derive(Clone, PartialEq, Eq)]
pub enum RegistryLocation {
    /// One SQLite file on a local disk.
    Sqlite(PathBuf),
    /// A PostgreSQL database: `postgres://USER@HOST:PORT/DATABASE`. The password comes from
    /// `PGPASSWORD` or a password file (`PGPASSFILE`, default `~/.pgpass`), as libpq's do; one
    /// written in the URL works too but shows in the process list.
    Postgres(url::Url),
}

impl RegistryLocation {
    /// `postgres://...` or `postgresql://...` is a PostgreSQL database, `sqlite://PATH` or a
    /// plain path a SQLite file.
    pub fn parse(text: &str) -> Result<RegistryLocation, StoreError> {
        let invalid = |message: String| StoreError::RegistryLocation {
            location: redact_url_text(text),
            message,
        };
        let Some((scheme, rest)) = text.split_once("://") else {
            return Ok(RegistryLocation::Sqlite(PathBuf::from(text)));
        };
        match scheme {
            "postgres" | "postgresql" => {
                let url = url::Url::parse(text).map_err(|e| invalid(e.to_string()))?;
                if url.host_str().is_none_or(str::is_empty) {
                    return Err(invalid("a PostgreSQL URL names its host".into()));
                }
                Ok(RegistryLocation::Postgres(url))
            }
            "sqlite" if !rest.is_empty() => Ok(RegistryLocation::Sqlite(PathBuf::from(rest))),
            _ => Err(invalid(format!(
                "expected postgres://USER@HOST:PORT/DATABASE, sqlite://PATH or a path, not a {scheme}:// URL"
            ))),
        }
    }
}

impl fmt::Display for RegistryLocation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RegistryLocation::Sqlite(path) => write!(f, "{}", path.display()),
            RegistryLocation::Postgres(url) => f.write_str(&redact_url(url)),
        }
    }
}

impl fmt::Debug for RegistryLocation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "RegistryLocation({self})")
    }
}

/// The URL with its password, if any, replaced by `***`.
fn redact_url(url: &url::Url) -> String {
    let mut shown = url.clone();
    if shown.password().is_some() {
        let _ = shown.set_password(Some("***"));
    }
    shown.to_string()
}

/// [`redact_url`] for text that may not parse as a URL: everything between `://USER:` and the
/// last `@` of the authority is hidden.
fn redact_url_text(text: &str) -> String {
    if let Ok(url) = url::Url::parse(text) {
        return redact_url(&url);
    }
    let Some((scheme, rest)) = text.split_once("://") else {
        return text.to_owned();
    };
    let authority_end = rest.find('/').unwrap_or(rest.len());
    let (authority, path) = rest.split_at(authority_end);
    match (authority.rfind('@'), authority.find(':')) {
        (Some(at), Some(colon)) if colon < at => {
            format!(
                "{scheme}://{}:***{}{path}",
                &authority[..colon],
                &authority[at..]
            )
        }
        _ => text.to_owned(),
    }
}

#[derive(Clone, Debug)]
pub struct Registry {
    pool: AnyPool,
    backend: Backend,
    /// The location as errors and `status` show it: never with a password.
    shown: String,
    path: Option<PathBuf>,
}

/// One expanded stage instance of an experiment, as the pipeline planned it.
#[derive(Clone, Debug, Serialize)]
pub struct NodeRecord {
    pub node_id: String,
    pub stage: String,
    pub kind: String,
    pub axes_json: String,
    pub seed: i64,
    pub group_id: String,
    pub params_json: String,
    /// Unknown (None) until every input's content is known.
    pub current_key: Option<String>,
}

/// Nodes that differ only in their seed.
#[derive(Clone, Debug, Serialize)]
pub struct SeedGroupRecord {
    pub group_id: String,
    pub stage: String,
    pub axes_json: String,
    pub n_seeds: i64,
}

/// Who holds a running execution.
#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
pub struct Lease {
    pub host: String,
    pub pid: u32,
    pub runner_id: String,
}

#[derive(Clone, Debug, Serialize)]
pub struct HeldLease {
    pub execution_id: i64,
    pub lease: Lease,
    pub heartbeat_at_ms: i64,
}

/// Decides whether a running execution's holder is gone, so its lease can be reclaimed.
pub struct Liveness<'a> {
    pub this_host: &'a str,
    /// A holder whose heartbeat is older than this is dead wherever it runs.
    pub stale_after_ms: i64,
    /// For holders on this host: whether the process still exists.
    pub pid_alive: &'a (dyn Fn(u32) -> bool + Sync),
}

impl Liveness<'_> {
    fn is_dead(&self, held: &HeldLease, now: i64) -> bool {
        let stale = now - held.heartbeat_at_ms > self.stale_after_ms;
        let gone_locally = held.lease.host == self.this_host && !(self.pid_alive)(held.lease.pid);
        stale || gone_locally
    }
}

#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
pub struct OutputRecord {
    pub name: String,
    pub hash: ContentHash,
}

#[derive(Debug)]
pub enum Claim {
    /// This runner now holds the node's execution.
    Claimed {
        execution_id: i64,
        reclaimed: Option<HeldLease>,
    },
    /// Another runner finished the same key in the meantime.
    AlreadyDone {
        execution_id: i64,
        outputs: Vec<OutputRecord>,
    },
    /// Another live runner is executing the same key.
    HeldBy(HeldLease),
}

pub struct ClaimRequest<'a> {
    pub experiment_id: i64,
    pub node_id: &'a str,
    pub key: &'a str,
    pub preimage_json: &'a str,
    pub lease: &'a Lease,
    pub log_path: &'a str,
    /// Why the node runs, as the plan says it.
    pub reason: &'a str,
}

#[derive(Clone, Debug, Default)]
pub struct FinishedExecution {
    pub outputs: Vec<FinishedOutput>,
    pub metrics: Vec<(String, f64)>,
    pub series: Vec<SeriesPoint>,
    pub wall_ms: i64,
    pub peak_rss_bytes: i64,
}

#[derive(Clone, Debug)]
pub struct FinishedOutput {
    pub name: String,
    pub hash: ContentHash,
    pub size_bytes: u64,
    pub format: String,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SeriesPoint {
    pub name: String,
    pub step: i64,
    pub value: f64,
}

/// The newest point of one series of a running execution.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct RunningSeries {
    pub node_id: String,
    pub name: String,
    pub step: i64,
    pub value: f64,
    pub started_at_ms: Option<i64>,
}

#[derive(Clone, Debug, Serialize)]
pub struct ExperimentRow {
    pub id: i64,
    pub name: String,
    pub path: String,
    pub spec_hash: String,
    /// The `--set PATH=VALUE` overrides of the latest plan, in order.
    pub overrides: Vec<String>,
    pub updated_at_ms: i64,
}

#[derive(Clone, Debug, Serialize)]
pub struct ExperimentProgress {
    pub experiment: ExperimentRow,
    pub n_nodes: i64,
    pub n_done: i64,
    pub n_running: i64,
    pub n_failed: i64,
    pub n_seed_groups: i64,
    pub n_seed_groups_complete: i64,
}

#[derive(Clone, Debug, Serialize)]
pub struct SeedGroupProgress {
    pub group: SeedGroupRecord,
    pub n_done: i64,
}

#[derive(Clone, Debug, Serialize)]
pub struct ExecutionRow {
    pub id: i64,
    pub experiment: String,
    pub node_id: String,
    pub key: Option<String>,
    pub state: String,
    pub host: Option<String>,
    pub pid: Option<i64>,
    pub heartbeat_at_ms: Option<i64>,
    pub queued_at_ms: i64,
    pub started_at_ms: Option<i64>,
    pub finished_at_ms: Option<i64>,
    pub wall_ms: Option<i64>,
    pub peak_rss_bytes: Option<i64>,
    pub error: Option<String>,
    pub log_path: Option<String>,
    /// Why it ran (schema version 2 on).
    pub reason: Option<String>,
}

#[derive(Clone, Debug, Default)]
pub struct ExecutionFilter {
    pub experiment: Option<String>,
    pub state: Option<String>,
    pub stage: Option<String>,
    pub node_id: Option<String>,
    pub since_ms: Option<i64>,
    pub limit: Option<i64>,
}

/// A metric of a node whose current key is done: what reports average over seed groups.
#[derive(Clone, Debug, Serialize)]
pub struct NodeMetric {
    pub node_id: String,
    pub stage: String,
    pub group_id: String,
    pub axes_json: String,
    pub seed: i64,
    pub name: String,
    pub value: f64,
    /// The node's current key and the execution the value is from.
    pub key: String,
    pub execution_id: i64,
}

/// One output artifact of a node's done execution.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct NodeOutput {
    pub node_id: String,
    pub stage: String,
    pub group_id: String,
    pub axes_json: String,
    pub seed: i64,
    pub key: String,
    pub output: String,
    pub hash: ContentHash,
}

/// Metrics the registry itself knows of every done execution, beside the ones its stage
/// records: wall time and peak memory. Stages never record names under `run.`.
pub const RUN_WALL_TIME_METRIC: &str = "run.wall_time_s";
pub const RUN_PEAK_RSS_METRIC: &str = "run.peak_rss_mib";

/// A node without a done execution of its current key.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct NodeNotDone {
    pub node_id: String,
    pub stage: String,
    /// The latest execution's state (`failed`, `running`, `cancelled`, ...), if any.
    pub state: Option<String>,
    pub error: Option<String>,
}

/// A job a batch scheduler holds for a node.
#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
pub struct BatchJob {
    pub node_id: String,
    /// `slurm`.
    pub scheduler: String,
    /// The scheduler's id of the job.
    pub job_id: String,
    /// The experiment's spec hash and the build of the binary that submitted it: the job
    /// refuses to run anything else.
    pub spec_hash: String,
    pub build: String,
    pub submitted_at_ms: i64,
}

/// One point of a node's series, with the node's coordinates.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct NodeSeriesPoint {
    pub node_id: String,
    pub group_id: String,
    pub axes_json: String,
    pub seed: i64,
    pub name: String,
    pub step: i64,
    pub value: f64,
    /// From an execution still running.
    pub running: bool,
}

const EXECUTION_COLUMNS: &str = "e.id, x.name AS experiment, e.node_id, e.key, e.state, e.host, e.pid, e.heartbeat_at_ms, \
     e.queued_at_ms, e.started_at_ms, e.finished_at_ms, e.wall_ms, e.peak_rss_bytes, e.error, e.log_path, e.reason";

impl Registry {
    /// Opens (creating if needed) and migrates the registry at `location`.
    pub async fn open_at(location: &RegistryLocation) -> Result<Registry, StoreError> {
        match location {
            RegistryLocation::Sqlite(path) => Self::open(path).await,
            RegistryLocation::Postgres(url) => Self::open_postgres(url).await,
        }
    }

    /// Opens (creating if needed) and migrates the SQLite registry at `path`.
    ///
    /// Creating the file, switching it to WAL and migrating happen under an exclusive lock on
    /// `PATH.lock`, so runners started at the same instant on a fresh store take turns.
    /// SQLite's busy timeout does not cover them: the switch to WAL on a new file fails at once
    /// with "database is locked" while another connection is opening it.
    pub async fn open(path: &Path) -> Result<Registry, StoreError> {
        sqlx::any::install_default_drivers();
        let shown = path.display().to_string();
        let directory = path.parent().filter(|p| !p.as_os_str().is_empty());
        if let Some(file_system) = network_file_system(directory.unwrap_or(Path::new("."))) {
            return Err(StoreError::NetworkFileSystem {
                path: path.to_path_buf(),
                file_system,
            });
        }
        let url = sqlite_url(path);
        let lock = Self::lock_for_opening(path).await?;
        let busy_ms = BUSY_TIMEOUT.as_millis();
        let pool = AnyPoolOptions::new()
            .max_connections(4)
            .after_connect(move |connection, _| {
                Box::pin(async move {
                    connection
                        .execute(AssertSqlSafe(format!(
                            "PRAGMA busy_timeout = {busy_ms}; PRAGMA foreign_keys = ON; PRAGMA synchronous = NORMAL"
                        )))
                        .await
                        .map(|_| ())
                })
            })
            .connect(&url)
            .await
            .map_err(|source| StoreError::Database {
                action: "opening",
                registry: shown.clone(),
                source,
            })?;
        let registry = Registry {
            pool,
            backend: Backend::Sqlite,
            shown,
            path: Some(path.to_path_buf()),
        };
        // The journal mode is the file's, kept across connections.
        sqlx::query("PRAGMA journal_mode = WAL")
            .execute(&registry.pool)
            .await
            .map_err(registry.db("switching to write-ahead logging"))?;
        registry.migrate().await?;
        drop(lock);
        Ok(registry)
    }

    async fn open_postgres(url: &url::Url) -> Result<Registry, StoreError> {
        sqlx::any::install_default_drivers();
        let shown = redact_url(url);
        let lock_timeout_ms = BUSY_TIMEOUT.as_millis();
        let pool = AnyPoolOptions::new()
            .max_connections(4)
            .acquire_timeout(Duration::from_secs(30))
            .after_connect(move |connection, _| {
                Box::pin(async move {
                    connection
                        .execute(AssertSqlSafe(format!(
                            "SET lock_timeout = {lock_timeout_ms}; SET client_min_messages = warning"
                        )))
                        .await
                        .map(|_| ())
                })
            })
            .connect(url.as_str())
            .await
            .map_err(|source| StoreError::Database {
                action: "connecting",
                registry: shown.clone(),
                source: redact_error(source),
            })?;
        let registry = Registry {
            pool,
            backend: Backend::Postgres,
            shown,
            path: None,
        };
        registry.migrate().await?;
        Ok(registry)
    }

    /// Waits (off the async threads) for the exclusive lock that serialises opening.
    async fn lock_for_opening(path: &Path) -> Result<std::fs::File, StoreError> {
        let mut lock_path = path.as_os_str().to_owned();
        lock_path.push(".lock");
        let lock_path = PathBuf::from(lock_path);
        tokio::task::spawn_blocking(move || {
            let file = std::fs::OpenOptions::new()
                .create(true)
                .truncate(false)
                .write(true)
                .open(&lock_path)
                .map_err(StoreError::io(
                    "creating the registry's lock file",
                    &lock_path,
                ))?;
            file.lock().map_err(StoreError::io(
                "locking the registry for opening",
                &lock_path,
            ))?;
            Ok(file)
        })
        .await
        .expect("the lock task does not panic")
    }

    /// The SQLite file, for a SQLite registry.
    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }

    /// Where the registry is, as it may be shown: a path, or a URL without its password.
    pub fn location(&self) -> &str {
        &self.shown
    }

    fn db(&self, action: &'static str) -> impl FnOnce(sqlx::Error) -> StoreError + '_ {
        move |source| StoreError::Database {
            action,
            registry: self.shown.clone(),
            source: redact_error(source),
        }
    }

    /// Inserts `rows` with one multi-row statement per [`ROWS_PER_INSERT`] of them:
    /// `statement.insert` is the text before the rows (`INSERT INTO t (a, b) VALUES`),
    /// `statement.row` one row's placeholders (`(?, ?)`, numbered across the rows), and
    /// `statement.then` what follows them (an `ON CONFLICT` clause); `bind` binds one row's
    /// values in its placeholders' order.
    async fn insert_rows<'r, T>(
        &self,
        connection: &mut AnyConnection,
        statement: RowsInsert,
        rows: &'r [T],
        bind: impl Fn(AnyQuery<'r>, &'r T) -> AnyQuery<'r>,
    ) -> Result<(), StoreError> {
        for chunk in rows.chunks(ROWS_PER_INSERT) {
            let sql = format!(
                "{} {}{}",
                statement.insert,
                numbered_rows(statement.row, chunk.len()),
                statement.then
            );
            let mut query = sqlx::query(AssertSqlSafe(sql));
            for row in chunk {
                query = bind(query, row);
            }
            query
                .execute(&mut *connection)
                .await
                .map_err(self.db(statement.action))?;
        }
        Ok(())
    }

    /// Starts a transaction that holds the registry's write lock from its first statement.
    async fn begin_write(
        &self,
        action: &'static str,
    ) -> Result<sqlx::Transaction<'static, sqlx::Any>, StoreError> {
        match self.backend {
            Backend::Sqlite => self
                .pool
                .begin_with("BEGIN IMMEDIATE")
                .await
                .map_err(self.db(action)),
            Backend::Postgres => {
                let mut tx = self.pool.begin().await.map_err(self.db(action))?;
                sqlx::query("SELECT pg_advisory_xact_lock($1)")
                    .bind(POSTGRES_WRITE_LOCK)
                    .execute(&mut *tx)
                    .await
                    .map_err(self.db(action))?;
                Ok(tx)
            }
        }
    }

    async fn schema_version(&self, tx: &mut AnyConnection) -> Result<i64, StoreError> {
        match self.backend {
            Backend::Sqlite => sqlx::query_scalar("PRAGMA user_version")
                .fetch_one(&mut *tx)
                .await
                .map_err(self.db("reading schema version")),
            Backend::Postgres => {
                sqlx::query("CREATE TABLE IF NOT EXISTS schema_version (version BIGINT NOT NULL)")
                    .execute(&mut *tx)
                    .await
                    .map_err(self.db("reading schema version"))?;
                let version: Option<i64> =
                    sqlx::query_scalar("SELECT MAX(version) FROM schema_version")
                        .fetch_one(&mut *tx)
                        .await
                        .map_err(self.db("reading schema version"))?;
                Ok(version.unwrap_or(0))
            }
        }
    }

    async fn set_schema_version(
        &self,
        tx: &mut AnyConnection,
        version: i64,
    ) -> Result<(), StoreError> {
        let statement = match self.backend {
            Backend::Sqlite => format!("PRAGMA user_version = {version}"),
            Backend::Postgres => {
                format!("DELETE FROM schema_version; INSERT INTO schema_version VALUES ({version})")
            }
        };
        sqlx::raw_sql(AssertSqlSafe(statement))
            .execute(&mut *tx)
            .await
            .map_err(self.db("writing schema version"))?;
        Ok(())
    }

    async fn migrate(&self) -> Result<(), StoreError> {
        let migrations = match self.backend {
            Backend::Sqlite => SQLITE_MIGRATIONS,
            Backend::Postgres => POSTGRES_MIGRATIONS,
        };
        let mut tx = self.begin_write("starting migration").await?;
        let version = self.schema_version(&mut tx).await?;
        let supported = migrations.len() as i64;
        if version > supported {
            return Err(StoreError::SchemaTooNew {
                registry: self.shown.clone(),
                found: version,
                supported,
            });
        }
        for migration in &migrations[version as usize..] {
            sqlx::raw_sql(AssertSqlSafe(*migration))
                .execute(&mut *tx)
                .await
                .map_err(self.db("migrating"))?;
        }
        if version < supported {
            self.set_schema_version(&mut tx, supported).await?;
        }
        tx.commit().await.map_err(self.db("committing migration"))
    }

    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// Records an experiment and the nodes its current plan expands to, replacing the previous
    /// plan's node list (executions are history and stay).
    pub async fn record_plan(
        &self,
        name: &str,
        path: &str,
        spec_hash: &str,
        overrides: &[String],
        nodes: &[NodeRecord],
        groups: &[SeedGroupRecord],
    ) -> Result<i64, StoreError> {
        self.record_partial_plan(
            name,
            path,
            spec_hash,
            overrides,
            nodes,
            groups,
            MissingKeys::Clear,
        )
        .await
    }

    /// [`Registry::record_plan`] of a plan of some targets only: a node without a key keeps
    /// the one recorded before (a run of one node does not forget the others' keys).
    #[allow(clippy::too_many_arguments)]
    pub async fn record_partial_plan(
        &self,
        name: &str,
        path: &str,
        spec_hash: &str,
        overrides: &[String],
        nodes: &[NodeRecord],
        groups: &[SeedGroupRecord],
        missing_keys: MissingKeys,
    ) -> Result<i64, StoreError> {
        let now = now_ms();
        let overrides_json = serde_json::to_string(overrides).expect("strings serialise");
        let mut tx = self.begin_write("recording plan").await?;
        let experiment_id: i64 = sqlx::query_scalar(
            "INSERT INTO experiments (name, path, spec_hash, overrides_json, created_at_ms, updated_at_ms) VALUES ($1, $2, $3, $4, $5, $6)
             ON CONFLICT(name) DO UPDATE SET path = excluded.path, spec_hash = excluded.spec_hash,
               overrides_json = excluded.overrides_json, updated_at_ms = excluded.updated_at_ms
             RETURNING id",
        )
        .bind(name)
        .bind(path)
        .bind(spec_hash)
        .bind(&overrides_json)
        .bind(now)
        .bind(now)
        .fetch_one(&mut *tx)
        .await
        .map_err(self.db("recording experiment"))?;
        let kept: HashMap<String, String> = if missing_keys == MissingKeys::KeepRecorded {
            sqlx::query(
                "SELECT node_id, current_key FROM nodes WHERE experiment_id = $1 AND current_key IS NOT NULL",
            )
            .bind(experiment_id)
            .fetch_all(&mut *tx)
            .await
            .map_err(self.db("reading node keys"))?
            .into_iter()
            .map(|r| (r.get(0), r.get(1)))
            .collect()
        } else {
            HashMap::new()
        };
        sqlx::query("DELETE FROM nodes WHERE experiment_id = $1")
            .bind(experiment_id)
            .execute(&mut *tx)
            .await
            .map_err(self.db("replacing nodes"))?;
        sqlx::query("DELETE FROM seed_groups WHERE experiment_id = $1")
            .bind(experiment_id)
            .execute(&mut *tx)
            .await
            .map_err(self.db("replacing seed groups"))?;
        let seed_groups = RowsInsert {
            insert: "INSERT INTO seed_groups (group_id, experiment_id, stage, axes_json, n_seeds) VALUES",
            row: "(?, ?, ?, ?, ?)",
            then: "",
            action: "recording seed groups",
        };
        self.insert_rows(&mut tx, seed_groups, groups, |query, g| {
            query
                .bind(&g.group_id)
                .bind(experiment_id)
                .bind(&g.stage)
                .bind(&g.axes_json)
                .bind(g.n_seeds)
        })
        .await?;
        let node_rows = RowsInsert {
            insert: "INSERT INTO nodes (experiment_id, node_id, stage, kind, axes_json, seed, group_id, params_json, current_key) VALUES",
            row: "(?, ?, ?, ?, ?, ?, ?, ?, ?)",
            then: "",
            action: "recording nodes",
        };
        self.insert_rows(&mut tx, node_rows, nodes, |query, n| {
            query
                .bind(experiment_id)
                .bind(&n.node_id)
                .bind(&n.stage)
                .bind(&n.kind)
                .bind(&n.axes_json)
                .bind(n.seed)
                .bind(&n.group_id)
                .bind(&n.params_json)
                .bind(n.current_key.as_ref().or_else(|| kept.get(&n.node_id)))
        })
        .await?;
        tx.commit().await.map_err(self.db("committing plan"))?;
        Ok(experiment_id)
    }

    pub async fn set_current_key(
        &self,
        experiment_id: i64,
        node_id: &str,
        key: &str,
    ) -> Result<(), StoreError> {
        sqlx::query("UPDATE nodes SET current_key = $1 WHERE experiment_id = $2 AND node_id = $3")
            .bind(key)
            .bind(experiment_id)
            .bind(node_id)
            .execute(&self.pool)
            .await
            .map_err(self.db("recording node key"))?;
        Ok(())
    }

    /// Outputs of the newest done execution of every key.
    pub async fn done_outputs(&self) -> Result<HashMap<String, Vec<OutputRecord>>, StoreError> {
        let rows = sqlx::query(
            "SELECT e.key, o.name, o.artifact_hash FROM executions e JOIN outputs o ON o.execution_id = e.id
             WHERE e.state = 'done' AND e.id = (SELECT MAX(id) FROM executions d WHERE d.key = e.key AND d.state = 'done')
             ORDER BY e.key, o.name",
        )
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading cached outputs"))?;
        let mut by_key: HashMap<String, Vec<OutputRecord>> = HashMap::new();
        for row in rows {
            let key: String = row.get(0);
            let hash: String = row.get(2);
            by_key.entry(key).or_default().push(OutputRecord {
                name: row.get(1),
                hash: self.parse_hash(&hash)?,
            });
        }
        // A done execution with no outputs is still a cache entry.
        let empty = sqlx::query_scalar::<_, String>(
            "SELECT DISTINCT key FROM executions e WHERE state = 'done' AND NOT EXISTS (SELECT 1 FROM outputs o WHERE o.execution_id = e.id)",
        )
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading cached outputs"))?;
        for key in empty {
            by_key.entry(key).or_default();
        }
        Ok(by_key)
    }

    fn parse_hash(&self, hex: &str) -> Result<ContentHash, StoreError> {
        ContentHash::from_hex(hex).ok_or_else(|| StoreError::Corrupt {
            registry: self.shown.clone(),
            message: format!("artifact hash {hex:?} is not 64 hex digits"),
        })
    }

    /// For each node of the experiment: the key and pre-image of its newest done execution, the
    /// baseline a plan compares against to say why a node must run.
    pub async fn last_done_preimages(
        &self,
        experiment_id: i64,
    ) -> Result<HashMap<String, (String, String)>, StoreError> {
        let rows = sqlx::query(
            "SELECT e.node_id, e.key, k.preimage_json FROM executions e JOIN cache_keys k ON k.key = e.key
             WHERE e.experiment_id = $1 AND e.state IN ('done', 'invalidated') ORDER BY e.id",
        )
        .bind(experiment_id)
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading previous keys"))?;
        Ok(rows
            .into_iter()
            .map(|r| (r.get::<String, _>(0), (r.get(1), r.get(2))))
            .collect())
    }

    /// The newest execution state and error of each node, to tell "failed last time" apart from
    /// "never ran".
    pub async fn last_attempts(
        &self,
        experiment_id: i64,
    ) -> Result<HashMap<String, (String, Option<String>)>, StoreError> {
        let rows = sqlx::query(
            "SELECT node_id, state, error FROM executions WHERE experiment_id = $1 ORDER BY id",
        )
        .bind(experiment_id)
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading previous attempts"))?;
        Ok(rows
            .into_iter()
            .map(|r| (r.get::<String, _>(0), (r.get(1), r.get(2))))
            .collect())
    }

    pub async fn experiment_id(&self, name: &str) -> Result<Option<i64>, StoreError> {
        sqlx::query_scalar("SELECT id FROM experiments WHERE name = $1")
            .bind(name)
            .fetch_optional(&self.pool)
            .await
            .map_err(self.db("looking up experiment"))
    }

    pub async fn preimage(&self, key: &str) -> Result<Option<String>, StoreError> {
        sqlx::query_scalar("SELECT preimage_json FROM cache_keys WHERE key = $1")
            .bind(key)
            .fetch_optional(&self.pool)
            .await
            .map_err(self.db("reading key pre-image"))
    }

    /// Records that nodes are waiting to run in this batch.
    pub async fn enqueue(
        &self,
        experiment_id: i64,
        node_ids: &[String],
        lease: &Lease,
    ) -> Result<(), StoreError> {
        let now = now_ms();
        let mut tx = self.begin_write("queueing nodes").await?;
        let queued = RowsInsert {
            insert: "INSERT INTO executions (experiment_id, node_id, state, host, pid, runner_id, queued_at_ms) VALUES",
            row: "(?, ?, 'queued', ?, ?, ?, ?)",
            then: "",
            action: "queueing nodes",
        };
        self.insert_rows(&mut tx, queued, node_ids, |query, node_id| {
            query
                .bind(experiment_id)
                .bind(node_id)
                .bind(&lease.host)
                .bind(lease.pid as i64)
                .bind(&lease.runner_id)
                .bind(now)
        })
        .await?;
        tx.commit().await.map_err(self.db("queueing nodes"))
    }

    /// Claims the execution of a key for this runner, unless it is done or held by a live runner.
    /// A dead runner's lease is reclaimed: its execution becomes `abandoned`.
    pub async fn claim(
        &self,
        request: &ClaimRequest<'_>,
        liveness: &Liveness<'_>,
    ) -> Result<Claim, StoreError> {
        let now = now_ms();
        let mut tx = self.begin_write("claiming node").await?;
        let done: Option<i64> =
            sqlx::query_scalar("SELECT MAX(id) FROM executions WHERE key = $1 AND state = 'done'")
                .bind(request.key)
                .fetch_one(&mut *tx)
                .await
                .map_err(self.db("claiming node"))?;
        if let Some(execution_id) = done {
            let outputs = self.outputs_of(&mut tx, execution_id).await?;
            sqlx::query("UPDATE executions SET state = 'cached', finished_at_ms = $1 WHERE experiment_id = $2 AND node_id = $3 AND runner_id = $4 AND state = 'queued'")
                .bind(now)
                .bind(request.experiment_id)
                .bind(request.node_id)
                .bind(&request.lease.runner_id)
                .execute(&mut *tx)
                .await
                .map_err(self.db("claiming node"))?;
            tx.commit().await.map_err(self.db("claiming node"))?;
            return Ok(Claim::AlreadyDone {
                execution_id,
                outputs,
            });
        }
        let running = sqlx::query("SELECT id, host, pid, runner_id, heartbeat_at_ms FROM executions WHERE key = $1 AND state = 'running'")
            .bind(request.key)
            .fetch_optional(&mut *tx)
            .await
            .map_err(self.db("claiming node"))?;
        let mut reclaimed = None;
        if let Some(row) = running {
            let held = HeldLease {
                execution_id: row.get(0),
                lease: Lease {
                    host: row.get(1),
                    pid: row.get::<i64, _>(2) as u32,
                    runner_id: row.get(3),
                },
                heartbeat_at_ms: row.get(4),
            };
            if !liveness.is_dead(&held, now) {
                tx.commit().await.map_err(self.db("claiming node"))?;
                return Ok(Claim::HeldBy(held));
            }
            sqlx::query("UPDATE executions SET state = 'abandoned', finished_at_ms = $1, error = $2 WHERE id = $3")
                .bind(now)
                .bind(format!(
                    "lease of {}:{} (runner {}) expired; reclaimed by {}:{}",
                    held.lease.host, held.lease.pid, held.lease.runner_id, request.lease.host, request.lease.pid
                ))
                .bind(held.execution_id)
                .execute(&mut *tx)
                .await
                .map_err(self.db("reclaiming lease"))?;
            reclaimed = Some(held);
        }
        sqlx::query(
            "INSERT INTO cache_keys (key, preimage_json) VALUES ($1, $2) ON CONFLICT(key) DO NOTHING",
        )
        .bind(request.key)
        .bind(request.preimage_json)
        .execute(&mut *tx)
        .await
        .map_err(self.db("recording key"))?;
        let queued: Option<i64> = sqlx::query_scalar(
            "SELECT MIN(id) FROM executions WHERE experiment_id = $1 AND node_id = $2 AND runner_id = $3 AND state = 'queued'",
        )
        .bind(request.experiment_id)
        .bind(request.node_id)
        .bind(&request.lease.runner_id)
        .fetch_one(&mut *tx)
        .await
        .map_err(self.db("claiming node"))?;
        let execution_id = match queued {
            Some(id) => {
                sqlx::query(
                    "UPDATE executions SET state = 'running', key = $1, started_at_ms = $2, heartbeat_at_ms = $3, log_path = $4, reason = $5 WHERE id = $6",
                )
                .bind(request.key)
                .bind(now)
                .bind(now)
                .bind(request.log_path)
                .bind(request.reason)
                .bind(id)
                .execute(&mut *tx)
                .await
                .map_err(self.db("claiming node"))?;
                id
            }
            None => sqlx::query_scalar(
                "INSERT INTO executions (experiment_id, node_id, key, state, host, pid, runner_id, heartbeat_at_ms, queued_at_ms, started_at_ms, log_path, reason)
                 VALUES ($1, $2, $3, 'running', $4, $5, $6, $7, $8, $9, $10, $11) RETURNING id",
            )
            .bind(request.experiment_id)
            .bind(request.node_id)
            .bind(request.key)
            .bind(&request.lease.host)
            .bind(request.lease.pid as i64)
            .bind(&request.lease.runner_id)
            .bind(now)
            .bind(now)
            .bind(now)
            .bind(request.log_path)
            .bind(request.reason)
            .fetch_one(&mut *tx)
            .await
            .map_err(self.db("claiming node"))?,
        };
        tx.commit().await.map_err(self.db("claiming node"))?;
        Ok(Claim::Claimed {
            execution_id,
            reclaimed,
        })
    }

    async fn outputs_of(
        &self,
        tx: &mut AnyConnection,
        execution_id: i64,
    ) -> Result<Vec<OutputRecord>, StoreError> {
        let rows = sqlx::query(
            "SELECT name, artifact_hash FROM outputs WHERE execution_id = $1 ORDER BY name",
        )
        .bind(execution_id)
        .fetch_all(&mut *tx)
        .await
        .map_err(self.db("reading outputs"))?;
        rows.into_iter()
            .map(|r| {
                Ok(OutputRecord {
                    name: r.get(0),
                    hash: self.parse_hash(&r.get::<String, _>(1))?,
                })
            })
            .collect()
    }

    /// Renews the leases of every execution this runner holds.
    pub async fn heartbeat(&self, runner_id: &str) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE executions SET heartbeat_at_ms = $1 WHERE runner_id = $2 AND state = 'running'",
        )
        .bind(now_ms())
        .bind(runner_id)
        .execute(&self.pool)
        .await
        .map_err(self.db("renewing leases"))?;
        Ok(())
    }

    /// Records a successful execution: its artifacts, metrics and series, in one transaction,
    /// after the artifacts are durable in the store (the key is written only after success).
    pub async fn finish(
        &self,
        execution_id: i64,
        finished: &FinishedExecution,
    ) -> Result<(), StoreError> {
        let now = now_ms();
        let mut tx = self.begin_write("recording success").await?;
        for output in &finished.outputs {
            sqlx::query("INSERT INTO artifacts (hash, size_bytes, format, created_at_ms) VALUES ($1, $2, $3, $4) ON CONFLICT(hash) DO NOTHING")
                .bind(output.hash.as_str())
                .bind(output.size_bytes as i64)
                .bind(&output.format)
                .bind(now)
                .execute(&mut *tx)
                .await
                .map_err(self.db("recording artifact"))?;
            sqlx::query(
                "INSERT INTO outputs (execution_id, name, artifact_hash) VALUES ($1, $2, $3)",
            )
            .bind(execution_id)
            .bind(&output.name)
            .bind(output.hash.as_str())
            .execute(&mut *tx)
            .await
            .map_err(self.db("recording output"))?;
        }
        for (name, value) in &finished.metrics {
            sqlx::query(
                "INSERT INTO metrics (execution_id, name, value) VALUES ($1, $2, $3)
                 ON CONFLICT (execution_id, name) DO UPDATE SET value = excluded.value",
            )
            .bind(execution_id)
            .bind(name)
            .bind(value)
            .execute(&mut *tx)
            .await
            .map_err(self.db("recording metric"))?;
        }
        self.insert_series(&mut tx, execution_id, &finished.series)
            .await?;
        sqlx::query(
            "UPDATE executions SET state = 'done', finished_at_ms = $1, wall_ms = $2, peak_rss_bytes = $3, error = NULL WHERE id = $4",
        )
        .bind(now)
        .bind(finished.wall_ms)
        .bind(finished.peak_rss_bytes)
        .bind(execution_id)
        .execute(&mut *tx)
        .await
        .map_err(self.db("recording success"))?;
        tx.commit().await.map_err(self.db("recording success"))
    }

    async fn insert_series(
        &self,
        connection: &mut AnyConnection,
        execution_id: i64,
        points: &[SeriesPoint],
    ) -> Result<(), StoreError> {
        let series = RowsInsert {
            insert: "INSERT INTO series (execution_id, name, step, value) VALUES",
            row: "(?, ?, ?, ?)",
            then: " ON CONFLICT (execution_id, name, step) DO UPDATE SET value = excluded.value",
            action: "recording series",
        };
        self.insert_rows(connection, series, points, |query, point| {
            query
                .bind(execution_id)
                .bind(&point.name)
                .bind(point.step)
                .bind(point.value)
        })
        .await?;
        Ok(())
    }

    /// Records series points of a running execution as they come (a training's epochs), so
    /// that a report or `status` shows them before the node is done. Points are keyed by
    /// (name, step): recording them again on success changes nothing.
    pub async fn record_series(
        &self,
        execution_id: i64,
        points: &[SeriesPoint],
    ) -> Result<(), StoreError> {
        let mut tx = self.begin_write("recording series").await?;
        self.insert_series(&mut tx, execution_id, points).await?;
        tx.commit().await.map_err(self.db("recording series"))
    }

    /// The newest point of each series of every running execution of an experiment, by node.
    pub async fn running_series(
        &self,
        experiment_id: i64,
    ) -> Result<Vec<RunningSeries>, StoreError> {
        let rows = sqlx::query(
            "SELECT e.node_id, s.name, s.step, s.value, e.started_at_ms FROM executions e \
             JOIN series s ON s.execution_id = e.id \
             WHERE e.experiment_id = $1 AND e.state = 'running' \
             AND s.step = (SELECT MAX(step) FROM series t WHERE t.execution_id = e.id AND t.name = s.name) \
             ORDER BY e.node_id, s.name",
        )
        .bind(experiment_id)
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading running series"))?;
        Ok(rows
            .into_iter()
            .map(|row| RunningSeries {
                node_id: row.get(0),
                name: row.get(1),
                step: row.get(2),
                value: row.get(3),
                started_at_ms: row.get(4),
            })
            .collect())
    }

    /// Ends an execution that did not succeed (`failed`, `cancelled`).
    pub async fn end_unsuccessfully(
        &self,
        execution_id: i64,
        state: &str,
        error: &str,
        wall_ms: i64,
    ) -> Result<(), StoreError> {
        sqlx::query("UPDATE executions SET state = $1, finished_at_ms = $2, wall_ms = $3, error = $4 WHERE id = $5")
            .bind(state)
            .bind(now_ms())
            .bind(wall_ms)
            .bind(error)
            .bind(execution_id)
            .execute(&self.pool)
            .await
            .map_err(self.db("recording failure"))?;
        Ok(())
    }

    /// Ends this runner's queued executions that never started (`skipped` after an upstream
    /// failure, `cancelled` after Ctrl-C), with the reason.
    pub async fn end_queued(
        &self,
        runner_id: &str,
        node_ids: &[String],
        state: &str,
        reason: &str,
    ) -> Result<(), StoreError> {
        let now = now_ms();
        let mut tx = self.begin_write("ending queued nodes").await?;
        for node_id in node_ids {
            sqlx::query("UPDATE executions SET state = $1, finished_at_ms = $2, error = $3 WHERE runner_id = $4 AND node_id = $5 AND state = 'queued'")
                .bind(state)
                .bind(now)
                .bind(reason)
                .bind(runner_id)
                .bind(node_id)
                .execute(&mut *tx)
                .await
                .map_err(self.db("ending queued nodes"))?;
        }
        tx.commit().await.map_err(self.db("ending queued nodes"))
    }

    /// Marks the done executions of a key whose artifacts are missing or corrupt, so that the key
    /// is computed again instead of trusted.
    pub async fn invalidate_key(&self, key: &str, reason: &str) -> Result<(), StoreError> {
        sqlx::query("UPDATE executions SET state = 'invalidated', error = $1 WHERE key = $2 AND state = 'done'")
            .bind(reason)
            .bind(key)
            .execute(&self.pool)
            .await
            .map_err(self.db("invalidating key"))?;
        Ok(())
    }

    pub async fn experiments(&self) -> Result<Vec<ExperimentRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT id, name, path, spec_hash, updated_at_ms, overrides_json FROM experiments ORDER BY name",
        )
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("listing experiments"))?;
        rows.into_iter()
            .map(|r| {
                let overrides_json: String = r.get(5);
                let overrides =
                    serde_json::from_str(&overrides_json).map_err(|e| StoreError::Corrupt {
                        registry: self.shown.clone(),
                        message: format!("experiments.overrides_json {overrides_json:?}: {e}"),
                    })?;
                Ok(ExperimentRow {
                    id: r.get(0),
                    name: r.get(1),
                    path: r.get(2),
                    spec_hash: r.get(3),
                    overrides,
                    updated_at_ms: r.get(4),
                })
            })
            .collect()
    }

    /// One recorded experiment by name.
    pub async fn experiment(&self, name: &str) -> Result<Option<ExperimentRow>, StoreError> {
        Ok(self
            .experiments()
            .await?
            .into_iter()
            .find(|e| e.name == name))
    }

    /// Progress of every experiment: a node is done when its current key has a done execution.
    pub async fn progress(&self) -> Result<Vec<ExperimentProgress>, StoreError> {
        let mut progress = Vec::new();
        for experiment in self.experiments().await? {
            let row = sqlx::query(
                "SELECT COUNT(*),
                   SUM(CASE WHEN EXISTS (SELECT 1 FROM executions e WHERE e.key = n.current_key AND e.state = 'done') THEN 1 ELSE 0 END),
                   SUM(CASE WHEN EXISTS (SELECT 1 FROM executions e WHERE e.experiment_id = n.experiment_id AND e.node_id = n.node_id AND e.state = 'running') THEN 1 ELSE 0 END),
                   SUM(CASE WHEN (SELECT e.state FROM executions e WHERE e.experiment_id = n.experiment_id AND e.node_id = n.node_id ORDER BY e.id DESC LIMIT 1) = 'failed' THEN 1 ELSE 0 END)
                 FROM nodes n WHERE n.experiment_id = $1",
            )
            .bind(experiment.id)
            .fetch_one(&self.pool)
            .await
            .map_err(self.db("reading progress"))?;
            let groups = self.seed_group_progress(experiment.id).await?;
            progress.push(ExperimentProgress {
                n_nodes: row.get(0),
                n_done: row.get::<Option<i64>, _>(1).unwrap_or(0),
                n_running: row.get::<Option<i64>, _>(2).unwrap_or(0),
                n_failed: row.get::<Option<i64>, _>(3).unwrap_or(0),
                n_seed_groups: groups.len() as i64,
                n_seed_groups_complete: groups
                    .iter()
                    .filter(|g| g.n_done == g.group.n_seeds)
                    .count() as i64,
                experiment,
            });
        }
        Ok(progress)
    }

    /// Every seed group of an experiment with how many of its seeds are done.
    pub async fn seed_group_progress(
        &self,
        experiment_id: i64,
    ) -> Result<Vec<SeedGroupProgress>, StoreError> {
        let rows = sqlx::query(
            // One pass over the nodes, grouped (nodes have no index by group: a subquery per
            // group scanned them all, 11 s for 1,250 groups of 8).
            "SELECT g.group_id, g.stage, g.axes_json, g.n_seeds, COALESCE(d.n_done, 0)
             FROM seed_groups g
             LEFT JOIN (SELECT n.group_id, COUNT(*) AS n_done FROM nodes n
                        WHERE n.experiment_id = $1
                          AND EXISTS (SELECT 1 FROM executions e WHERE e.key = n.current_key AND e.state = 'done')
                        GROUP BY n.group_id) d ON d.group_id = g.group_id
             WHERE g.experiment_id = $1 ORDER BY g.stage, g.axes_json",
        )
        .bind(experiment_id)
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading seed groups"))?;
        Ok(rows
            .into_iter()
            .map(|r| SeedGroupProgress {
                group: SeedGroupRecord {
                    group_id: r.get(0),
                    stage: r.get(1),
                    axes_json: r.get(2),
                    n_seeds: r.get(3),
                },
                n_done: r.get(4),
            })
            .collect())
    }

    /// Scalar metrics of every node of the experiment whose current key is done.
    pub async fn current_metrics(&self, experiment_id: i64) -> Result<Vec<NodeMetric>, StoreError> {
        let rows = sqlx::query(
            "SELECT n.node_id, n.stage, n.group_id, n.axes_json, n.seed, m.name, m.value, n.current_key, e.id
             FROM nodes n
             JOIN executions e ON e.id = (SELECT MAX(id) FROM executions d WHERE d.key = n.current_key AND d.state = 'done')
             JOIN metrics m ON m.execution_id = e.id
             WHERE n.experiment_id = $1 ORDER BY n.stage, n.group_id, m.name, n.seed",
        )
        .bind(experiment_id)
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading metrics"))?;
        let mut metrics: Vec<NodeMetric> = rows
            .into_iter()
            .map(|r| NodeMetric {
                node_id: r.get(0),
                stage: r.get(1),
                group_id: r.get(2),
                axes_json: r.get(3),
                seed: r.get(4),
                name: r.get(5),
                value: r.get(6),
                key: r.get(7),
                execution_id: r.get(8),
            })
            .collect();
        // The run's own measures, as metrics of the execution that did the work (a cached
        // node reports the time its result took to make).
        let runs = sqlx::query(
            "SELECT n.node_id, n.stage, n.group_id, n.axes_json, n.seed, e.wall_ms, e.peak_rss_bytes, n.current_key, e.id
             FROM nodes n
             JOIN executions e ON e.id = (SELECT MAX(id) FROM executions d WHERE d.key = n.current_key AND d.state = 'done')
             WHERE n.experiment_id = $1",
        )
        .bind(experiment_id)
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading run times"))?;
        for r in runs {
            let measures = [
                (
                    RUN_WALL_TIME_METRIC,
                    r.get::<Option<i64>, _>(5).map(|ms| ms as f64 / 1000.0),
                ),
                (
                    RUN_PEAK_RSS_METRIC,
                    r.get::<Option<i64>, _>(6)
                        .map(|b| b as f64 / (1024.0 * 1024.0)),
                ),
            ];
            for (name, value) in measures {
                let Some(value) = value else { continue };
                metrics.push(NodeMetric {
                    node_id: r.get(0),
                    stage: r.get(1),
                    group_id: r.get(2),
                    axes_json: r.get(3),
                    seed: r.get(4),
                    name: name.to_owned(),
                    value,
                    key: r.get(7),
                    execution_id: r.get(8),
                });
            }
        }
        metrics.sort_by(|a, b| {
            (&a.stage, &a.group_id, &a.name, a.seed).cmp(&(&b.stage, &b.group_id, &b.name, b.seed))
        });
        Ok(metrics)
    }

    /// The named output of every done node of a stage, in seed group and seed order.
    pub async fn stage_outputs(
        &self,
        experiment_id: i64,
        stage: &str,
        output: &str,
    ) -> Result<Vec<NodeOutput>, StoreError> {
        let rows = sqlx::query(
            "SELECT n.node_id, n.stage, n.group_id, n.axes_json, n.seed, n.current_key, o.name, o.artifact_hash
             FROM nodes n
             JOIN executions e ON e.id = (SELECT MAX(id) FROM executions d WHERE d.key = n.current_key AND d.state = 'done')
             JOIN outputs o ON o.execution_id = e.id
             WHERE n.experiment_id = $1 AND n.stage = $2 AND o.name = $3
             ORDER BY n.group_id, n.seed",
        )
        .bind(experiment_id)
        .bind(stage)
        .bind(output)
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading outputs"))?;
        rows.into_iter()
            .map(|r| {
                let hash: String = r.get(7);
                Ok(NodeOutput {
                    node_id: r.get(0),
                    stage: r.get(1),
                    group_id: r.get(2),
                    axes_json: r.get(3),
                    seed: r.get(4),
                    key: r.get(5),
                    output: r.get(6),
                    hash: self.parse_hash(&hash)?,
                })
            })
            .collect()
    }

    /// Every node of an experiment that is not done, with its latest execution's state and
    /// error (no state: never started, as when a batch ran other targets).
    pub async fn nodes_not_done(&self, experiment_id: i64) -> Result<Vec<NodeNotDone>, StoreError> {
        let rows = sqlx::query(
            "SELECT n.node_id, n.stage, e.state, e.error FROM nodes n
             LEFT JOIN executions e ON e.id = (SELECT MAX(id) FROM executions x
                 WHERE x.experiment_id = n.experiment_id AND x.node_id = n.node_id)
             WHERE n.experiment_id = $1
               AND NOT EXISTS (SELECT 1 FROM executions d WHERE d.key = n.current_key AND d.state = 'done')
             ORDER BY n.stage, n.node_id",
        )
        .bind(experiment_id)
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading nodes"))?;
        Ok(rows
            .into_iter()
            .map(|r| NodeNotDone {
                node_id: r.get(0),
                stage: r.get(1),
                state: r.get(2),
                error: r.get(3),
            })
            .collect())
    }

    /// The series of every node of a stage: its done execution's, or while it runs, the
    /// running execution's so far.
    pub async fn stage_series(
        &self,
        experiment_id: i64,
        stage: &str,
    ) -> Result<Vec<NodeSeriesPoint>, StoreError> {
        let rows = sqlx::query(
            "SELECT n.node_id, n.group_id, n.axes_json, n.seed, s.name, s.step, s.value, e.state
             FROM nodes n
             JOIN executions e ON e.id = COALESCE(
                 (SELECT MAX(id) FROM executions d WHERE d.key = n.current_key AND d.state = 'done'),
                 (SELECT MAX(id) FROM executions r WHERE r.experiment_id = n.experiment_id
                     AND r.node_id = n.node_id AND r.state = 'running'))
             JOIN series s ON s.execution_id = e.id
             WHERE n.experiment_id = $1 AND n.stage = $2
             ORDER BY n.group_id, s.name, s.step, n.seed",
        )
        .bind(experiment_id)
        .bind(stage)
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading series"))?;
        Ok(rows
            .into_iter()
            .map(|r| NodeSeriesPoint {
                node_id: r.get(0),
                group_id: r.get(1),
                axes_json: r.get(2),
                seed: r.get(3),
                name: r.get(4),
                step: r.get(5),
                value: r.get(6),
                running: r.get::<String, _>(7) == "running",
            })
            .collect())
    }

    pub async fn executions(
        &self,
        filter: &ExecutionFilter,
    ) -> Result<Vec<ExecutionRow>, StoreError> {
        let mut sql = format!(
            "SELECT {EXECUTION_COLUMNS} FROM executions e JOIN experiments x ON x.id = e.experiment_id
             LEFT JOIN nodes n ON n.experiment_id = e.experiment_id AND n.node_id = e.node_id WHERE 1 = 1"
        );
        let mut binds: Vec<String> = Vec::new();
        for (column, value) in [
            ("x.name", &filter.experiment),
            ("e.state", &filter.state),
            ("n.stage", &filter.stage),
            ("e.node_id", &filter.node_id),
        ] {
            if let Some(value) = value {
                binds.push(value.clone());
                sql.push_str(&format!(" AND {column} = ${}", binds.len()));
            }
        }
        if let Some(since) = filter.since_ms {
            sql.push_str(&format!(" AND e.queued_at_ms >= {since}"));
        }
        sql.push_str(" ORDER BY e.id DESC");
        if let Some(limit) = filter.limit {
            sql.push_str(&format!(" LIMIT {limit}"));
        }
        let mut query = sqlx::query(AssertSqlSafe(sql));
        for value in &binds {
            query = query.bind(value);
        }
        let rows = query
            .fetch_all(&self.pool)
            .await
            .map_err(self.db("listing executions"))?;
        Ok(rows.iter().map(execution_row).collect())
    }

    pub async fn node(
        &self,
        experiment: Option<&str>,
        node_id: &str,
    ) -> Result<Vec<(String, NodeRecord)>, StoreError> {
        let rows = sqlx::query(
            "SELECT x.name, n.node_id, n.stage, n.kind, n.axes_json, n.seed, n.group_id, n.params_json, n.current_key
             FROM nodes n JOIN experiments x ON x.id = n.experiment_id
             WHERE n.node_id = $1 AND ($2 IS NULL OR x.name = $2) ORDER BY x.name",
        )
        .bind(node_id)
        .bind(experiment)
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading node"))?;
        Ok(rows
            .into_iter()
            .map(|r| {
                (
                    r.get(0),
                    NodeRecord {
                        node_id: r.get(1),
                        stage: r.get(2),
                        kind: r.get(3),
                        axes_json: r.get(4),
                        seed: r.get(5),
                        group_id: r.get(6),
                        params_json: r.get(7),
                        current_key: r.get(8),
                    },
                )
            })
            .collect())
    }

    /// The newest done execution of a key with its outputs, metrics and series.
    pub async fn done_execution(
        &self,
        key: &str,
    ) -> Result<
        Option<(
            ExecutionRow,
            Vec<OutputRecord>,
            Vec<(String, f64)>,
            Vec<SeriesPoint>,
        )>,
        StoreError,
    > {
        let sql = format!(
            "SELECT {EXECUTION_COLUMNS} FROM executions e JOIN experiments x ON x.id = e.experiment_id
             WHERE e.key = $1 AND e.state = 'done' ORDER BY e.id DESC LIMIT 1"
        );
        let Some(row) = sqlx::query(AssertSqlSafe(sql))
            .bind(key)
            .fetch_optional(&self.pool)
            .await
            .map_err(self.db("reading execution"))?
        else {
            return Ok(None);
        };
        let execution = execution_row(&row);
        let mut conn = self
            .pool
            .acquire()
            .await
            .map_err(self.db("reading execution"))?;
        let outputs = self.outputs_of(&mut conn, execution.id).await?;
        let metrics =
            sqlx::query("SELECT name, value FROM metrics WHERE execution_id = $1 ORDER BY name")
                .bind(execution.id)
                .fetch_all(&mut *conn)
                .await
                .map_err(self.db("reading metrics"))?
                .into_iter()
                .map(|r| (r.get(0), r.get(1)))
                .collect();
        let series = self.read_series(&mut conn, execution.id).await?;
        Ok(Some((execution, outputs, metrics, series)))
    }

    async fn read_series(
        &self,
        connection: &mut AnyConnection,
        execution_id: i64,
    ) -> Result<Vec<SeriesPoint>, StoreError> {
        Ok(sqlx::query(
            "SELECT name, step, value FROM series WHERE execution_id = $1 ORDER BY name, step",
        )
        .bind(execution_id)
        .fetch_all(&mut *connection)
        .await
        .map_err(self.db("reading series"))?
        .into_iter()
        .map(|r| SeriesPoint {
            name: r.get(0),
            step: r.get(1),
            value: r.get(2),
        })
        .collect())
    }

    /// Every series point of one execution, whatever its state (a failed or running training
    /// keeps the epochs it reported).
    pub async fn series_of_execution(
        &self,
        execution_id: i64,
    ) -> Result<Vec<SeriesPoint>, StoreError> {
        let mut conn = self
            .pool
            .acquire()
            .await
            .map_err(self.db("reading series"))?;
        self.read_series(&mut conn, execution_id).await
    }

    /// Artifacts that a recorded node still needs: the outputs of the done execution of some
    /// node's current key. Everything else (older versions, removed experiments) is garbage.
    pub async fn referenced_artifacts(&self) -> Result<HashSet<String>, StoreError> {
        let hashes: Vec<String> = sqlx::query_scalar(
            "SELECT DISTINCT o.artifact_hash FROM outputs o JOIN executions e ON e.id = o.execution_id
             WHERE e.state = 'done' AND e.key IN (SELECT current_key FROM nodes WHERE current_key IS NOT NULL)",
        )
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading referenced artifacts"))?;
        Ok(hashes.into_iter().collect())
    }

    /// Records that garbage collection deleted these artifacts: executions that produced them
    /// are no longer cache entries (`invalidated`), and their rows go.
    pub async fn forget_artifacts(&self, hashes: &[String]) -> Result<(), StoreError> {
        let mut tx = self.begin_write("forgetting artifacts").await?;
        for hash in hashes {
            sqlx::query(
                "UPDATE executions SET state = 'invalidated', error = 'artifacts removed by gc'
                 WHERE state = 'done' AND id IN (SELECT execution_id FROM outputs WHERE artifact_hash = $1)",
            )
            .bind(hash)
            .execute(&mut *tx)
            .await
            .map_err(self.db("forgetting artifacts"))?;
            sqlx::query("DELETE FROM outputs WHERE artifact_hash = $1")
                .bind(hash)
                .execute(&mut *tx)
                .await
                .map_err(self.db("forgetting artifacts"))?;
            sqlx::query("DELETE FROM artifacts WHERE hash = $1")
                .bind(hash)
                .execute(&mut *tx)
                .await
                .map_err(self.db("forgetting artifacts"))?;
        }
        tx.commit().await.map_err(self.db("forgetting artifacts"))
    }

    /// Records jobs submitted to a batch scheduler for nodes of an experiment.
    pub async fn record_batch_jobs(
        &self,
        experiment_id: i64,
        jobs: &[BatchJob],
    ) -> Result<(), StoreError> {
        let mut tx = self.begin_write("recording batch jobs").await?;
        let batch_jobs = RowsInsert {
            insert: "INSERT INTO batch_jobs (experiment_id, node_id, scheduler, job_id, spec_hash, build, submitted_at_ms) VALUES",
            row: "(?, ?, ?, ?, ?, ?, ?)",
            then: "",
            action: "recording batch jobs",
        };
        self.insert_rows(&mut tx, batch_jobs, jobs, |query, job| {
            query
                .bind(experiment_id)
                .bind(&job.node_id)
                .bind(&job.scheduler)
                .bind(&job.job_id)
                .bind(&job.spec_hash)
                .bind(&job.build)
                .bind(job.submitted_at_ms)
        })
        .await?;
        tx.commit().await.map_err(self.db("recording batch jobs"))
    }

    /// The newest batch job of each node of an experiment that has one.
    pub async fn batch_jobs(&self, experiment_id: i64) -> Result<Vec<BatchJob>, StoreError> {
        let rows = sqlx::query(
            "SELECT node_id, scheduler, job_id, spec_hash, build, submitted_at_ms FROM batch_jobs b
             WHERE experiment_id = $1 AND submitted_at_ms = (SELECT MAX(submitted_at_ms) FROM batch_jobs c
                 WHERE c.experiment_id = b.experiment_id AND c.node_id = b.node_id)
             ORDER BY node_id, job_id",
        )
        .bind(experiment_id)
        .fetch_all(&self.pool)
        .await
        .map_err(self.db("reading batch jobs"))?;
        Ok(rows
            .into_iter()
            .map(|r| BatchJob {
                node_id: r.get(0),
                scheduler: r.get(1),
                job_id: r.get(2),
                spec_hash: r.get(3),
                build: r.get(4),
                submitted_at_ms: r.get(5),
            })
            .collect())
    }

    pub async fn load_file_hashes(
        &self,
    ) -> Result<Vec<(PathBuf, FileStamp, ContentHash)>, StoreError> {
        let rows = sqlx::query("SELECT path, size_bytes, mtime_ns, inode, hash FROM file_hashes")
            .fetch_all(&self.pool)
            .await
            .map_err(self.db("reading file hashes"))?;
        let mut entries = Vec::with_capacity(rows.len());
        for r in rows {
            let stamp = FileStamp {
                size_bytes: r.get::<i64, _>(1) as u64,
                mtime_ns: r.get(2),
                inode: r.get::<i64, _>(3) as u64,
            };
            entries.push((
                PathBuf::from(r.get::<String, _>(0)),
                stamp,
                self.parse_hash(&r.get::<String, _>(4))?,
            ));
        }
        Ok(entries)
    }

    pub async fn save_file_hashes(
        &self,
        entries: &[(PathBuf, FileStamp, ContentHash)],
    ) -> Result<(), StoreError> {
        if entries.is_empty() {
            return Ok(());
        }
        let mut tx = self.begin_write("writing file hashes").await?;
        let file_hashes = RowsInsert {
            insert: "INSERT INTO file_hashes (path, size_bytes, mtime_ns, inode, hash) VALUES",
            row: "(?, ?, ?, ?, ?)",
            then: " ON CONFLICT (path) DO UPDATE SET size_bytes = excluded.size_bytes, \
                   mtime_ns = excluded.mtime_ns, inode = excluded.inode, hash = excluded.hash",
            action: "writing file hashes",
        };
        self.insert_rows(
            &mut tx,
            file_hashes,
            entries,
            |query, (path, stamp, hash)| {
                query
                    .bind(path.to_string_lossy().into_owned())
                    .bind(stamp.size_bytes as i64)
                    .bind(stamp.mtime_ns)
                    .bind(stamp.inode as i64)
                    .bind(hash.as_str())
            },
        )
        .await?;
        tx.commit().await.map_err(self.db("writing file hashes"))
    }
}

/// A multi-row INSERT for [`Registry::insert_rows`].
struct RowsInsert {
    insert: &'static str,
    row: &'static str,
    then: &'static str,
    action: &'static str,
}

type AnyQuery<'q> = sqlx::query::Query<'q, sqlx::Any, sqlx::any::AnyArguments>;

/// `rows` copies of a row of `?` placeholders, numbered `$1, $2, ...` across the rows: the one
/// placeholder syntax both back ends accept.
fn numbered_rows(row: &str, rows: usize) -> String {
    let mut next = 0;
    let mut out = String::with_capacity(row.len() * rows * 2);
    for i in 0..rows {
        if i > 0 {
            out.push_str(", ");
        }
        for c in row.chars() {
            if c == '?' {
                next += 1;
                out.push_str(&format!("${next}"));
            } else {
                out.push(c);
            }
        }
    }
    out
}

/// A `sqlite://` URL for `path`, with the characters a URL gives meaning to escaped.
fn sqlite_url(path: &Path) -> String {
    let mut url = String::from("sqlite://");
    for c in path.to_string_lossy().chars() {
        match c {
            '%' | '?' | '#' | ' ' => url.push_str(&format!("%{:02X}", c as u32)),
            _ => url.push(c),
        }
    }
    url.push_str("?mode=rwc");
    url
}

/// A database error whose text may repeat the connection URL, with any password hidden.
fn redact_error(error: sqlx::Error) -> sqlx::Error {
    match error {
        sqlx::Error::Configuration(source) => {
            sqlx::Error::Configuration(redact_url_text(&source.to_string()).into())
        }
        other => other,
    }
}

/// The network file system `directory` is on, by its `statfs` magic number; None for a local
/// one (or where it cannot be told).
pub fn network_file_system(directory: &Path) -> Option<&'static str> {
    use std::os::unix::ffi::OsStrExt;
    let path = std::ffi::CString::new(directory.as_os_str().as_bytes()).ok()?;
    let mut stat: libc::statfs = unsafe { std::mem::zeroed() };
    // SAFETY: `path` is a NUL-terminated string and `stat` a writable statfs.
    if unsafe { libc::statfs(path.as_ptr(), &mut stat) } != 0 {
        return None;
    }
    network_file_system_of(stat.f_type as i64)
}

/// Network and cluster file systems by `statfs`'s `f_type` (Linux's magic numbers).
pub fn network_file_system_of(magic: i64) -> Option<&'static str> {
    // The magic numbers are u32 in the kernel; `f_type` may carry them sign-extended.
    Some(match magic as u32 {
        0x6969 => "nfs",
        0x517B => "smb",
        0xFF53_4D42 => "cifs",
        0xFE53_4D42 => "smb2",
        0x0BD0_0BD0 => "lustre",
        0x4750_4653 => "gpfs",
        0x1983_0326 => "beegfs",
        0x00C3_6400 => "ceph",
        0x5346_414F => "afs",
        0x0102_1997 => "9p",
        0x6B41_4653 => "afs (kafs)",
        _ => return None,
    })
}

fn execution_row(r: &AnyRow) -> ExecutionRow {
    ExecutionRow {
        id: r.get(0),
        experiment: r.get(1),
        node_id: r.get(2),
        key: r.get(3),
        state: r.get(4),
        host: r.get(5),
        pid: r.get(6),
        heartbeat_at_ms: r.get(7),
        queued_at_ms: r.get(8),
        started_at_ms: r.get(9),
        finished_at_ms: r.get(10),
        wall_ms: r.get(11),
        peak_rss_bytes: r.get(12),
        error: r.get(13),
        log_path: r.get(14),
        reason: r.get(15),
    }
}

/// What a recorded plan does with a node it gives no key: a plan of some targets only keeps
/// the key recorded before (a run of one node does not forget the others'), a whole plan clears
/// it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MissingKeys {
    Clear,
    KeepRecorded,
}

#[cfg(test)]
mod tests {
    use super::*;
    use sqlx::sqlite::{SqliteConnectOptions, SqlitePoolOptions};
    use std::str::FromStr;

    #[test]
    fn network_file_systems_are_told_from_local_ones() {
        assert_eq!(network_file_system_of(0x6969), Some("nfs"));
        // CIFS's magic as a sign-extended 32-bit f_type.
        assert_eq!(
            network_file_system_of(0xFF53_4D42u32 as i32 as i64),
            Some("cifs")
        );
        assert_eq!(network_file_system_of(0x0BD0_0BD0), Some("lustre"));
        // ext4, tmpfs, xfs, btrfs, overlayfs.
        for local in [0xEF53, 0x0102_1994, 0x5846_5342, 0x9123_683E, 0x794C_7630] {
            assert_eq!(network_file_system_of(local), None, "{local:#x}");
        }
        // The test's own temporary directory is local.
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(network_file_system(dir.path()), None);
        let error = StoreError::NetworkFileSystem {
            path: dir.path().join("registry.sqlite"),
            file_system: "nfs",
        }
        .to_string();
        assert!(error.contains("is on a network file system (nfs)") && error.contains("--store"));
    }

    #[tokio::test]
    async fn a_full_database_says_to_free_space() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("registry.sqlite");
        Registry::open(&path).await.unwrap().close().await;
        // One connection, so that the page limit below holds for every statement.
        let pool = AnyPoolOptions::new()
            .max_connections(1)
            .connect(&sqlite_url(&path))
            .await
            .unwrap();
        let pages: i64 = sqlx::query_scalar("PRAGMA page_count")
            .fetch_one(&pool)
            .await
            .unwrap();
        sqlx::query(AssertSqlSafe(format!("PRAGMA max_page_count = {pages}")))
            .execute(&pool)
            .await
            .unwrap();
        let registry = Registry {
            pool,
            backend: Backend::Sqlite,
            shown: path.display().to_string(),
            path: Some(path),
        };
        let nodes: Vec<NodeRecord> = (0..2000)
            .map(|i| NodeRecord {
                node_id: format!("node-{i}"),
                stage: "stage".into(),
                kind: "kind".into(),
                axes_json: "{}".into(),
                seed: 0,
                group_id: format!("group-{i}"),
                params_json: "{\"padding\": \"".to_owned() + &"x".repeat(200) + "\"}",
                current_key: None,
            })
            .collect();
        let error = registry
            .record_plan("full", "full.yaml", "h", &[], &nodes, &[])
            .await
            .unwrap_err();
        assert!(
            error.to_string().contains("database or disk is full"),
            "{error}"
        );
        assert_eq!(error.advice(), Some(crate::DISK_FULL_ADVICE));
    }

    #[tokio::test]
    async fn an_older_registry_is_migrated_in_place() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("old.sqlite");
        {
            let options = SqliteConnectOptions::from_str(&format!("sqlite://{}", path.display()))
                .unwrap()
                .create_if_missing(true);
            let pool = SqlitePoolOptions::new()
                .max_connections(1)
                .connect_with(options)
                .await
                .unwrap();
            sqlx::raw_sql(AssertSqlSafe(SQLITE_MIGRATIONS[0]))
                .execute(&pool)
                .await
                .unwrap();
            sqlx::query("PRAGMA user_version = 1")
                .execute(&pool)
                .await
                .unwrap();
            sqlx::query("INSERT INTO experiments (name, path, spec_hash, created_at_ms, updated_at_ms) VALUES ('kept', 'p', 'h', 0, 0)").execute(&pool).await.unwrap();
            pool.close().await;
        }
        let registry = Registry::open(&path).await.unwrap();
        let version: i64 = sqlx::query_scalar("PRAGMA user_version")
            .fetch_one(&registry.pool)
            .await
            .unwrap();
        assert_eq!(version, SQLITE_MIGRATIONS.len() as i64);
        assert_eq!(
            registry.experiments().await.unwrap()[0].name,
            "kept",
            "data survives the migration"
        );
        let id = registry.experiment_id("kept").await.unwrap().unwrap();
        let lease = Lease {
            host: "h".into(),
            pid: 1,
            runner_id: "r".into(),
        };
        let request = ClaimRequest {
            experiment_id: id,
            node_id: "n",
            key: "k",
            preimage_json: "{}",
            lease: &lease,
            log_path: "",
            reason: "new",
        };
        let alive = |_: u32| true;
        registry
            .claim(
                &request,
                &Liveness {
                    this_host: "h",
                    stale_after_ms: 1000,
                    pid_alive: &alive,
                },
            )
            .await
            .unwrap();
        assert_eq!(
            registry
                .executions(&ExecutionFilter::default())
                .await
                .unwrap()[0]
                .reason
                .as_deref(),
            Some("new")
        );
    }

    #[tokio::test]
    async fn a_newer_registry_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("new.sqlite");
        let registry = Registry::open(&path).await.unwrap();
        sqlx::query("PRAGMA user_version = 99")
            .execute(&registry.pool)
            .await
            .unwrap();
        registry.close().await;
        let error = Registry::open(&path).await.unwrap_err();
        assert!(
            error
                .to_string()
                .contains("schema version 99, newer than this xslider understands"),
            "{error}"
        );
    }
}

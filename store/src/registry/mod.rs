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
    include_str!("../../migrations/0001_registry.sql"),
    include_str!("../../migrations/0002_execution_reason.sql"),
    include_str!("../../migrations/0003_experiment_overrides.sql"),
    include_str!("../../migrations/0004_batch_jobs.sql"),
];
const POSTGRES_MIGRATIONS: &[&str] = &[
    include_str!("../../migrations/postgres/0001_registry.sql"),
    // Portable statements: the same file serves both.
    include_str!("../../migrations/0002_execution_reason.sql"),
    include_str!("../../migrations/0003_experiment_overrides.sql"),
    include_str!("../../migrations/0004_batch_jobs.sql"),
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

mod artifacts;
mod batch_jobs;
mod executions;
mod file_hashes;
mod plan;
mod queries;

pub use plan::MissingKeys;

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

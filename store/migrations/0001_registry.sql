-- xslider registry, schema version 1. Documented in docs/registry.md. Never edit a released
-- migration: add a new file and list it in store/src/registry.rs.

CREATE TABLE experiments (
    id            INTEGER PRIMARY KEY,
    name          TEXT NOT NULL UNIQUE,
    path          TEXT NOT NULL,
    spec_hash     TEXT NOT NULL,
    created_at_ms INTEGER NOT NULL,
    updated_at_ms INTEGER NOT NULL
);

CREATE TABLE seed_groups (
    group_id      TEXT NOT NULL,
    experiment_id INTEGER NOT NULL REFERENCES experiments(id) ON DELETE CASCADE,
    stage         TEXT NOT NULL,
    axes_json     TEXT NOT NULL,
    n_seeds       INTEGER NOT NULL,
    PRIMARY KEY (experiment_id, group_id)
);

CREATE TABLE nodes (
    experiment_id INTEGER NOT NULL REFERENCES experiments(id) ON DELETE CASCADE,
    node_id       TEXT NOT NULL,
    stage         TEXT NOT NULL,
    kind          TEXT NOT NULL,
    axes_json     TEXT NOT NULL,
    seed          INTEGER NOT NULL,
    group_id      TEXT NOT NULL,
    params_json   TEXT NOT NULL,
    current_key   TEXT,
    PRIMARY KEY (experiment_id, node_id)
);
CREATE INDEX nodes_by_key ON nodes(current_key);

CREATE TABLE cache_keys (
    key           TEXT PRIMARY KEY,
    preimage_json TEXT NOT NULL
);

CREATE TABLE executions (
    id              INTEGER PRIMARY KEY,
    experiment_id   INTEGER NOT NULL REFERENCES experiments(id) ON DELETE CASCADE,
    node_id         TEXT NOT NULL,
    key             TEXT,
    state           TEXT NOT NULL CHECK (state IN
                      ('queued', 'running', 'done', 'cached', 'failed', 'cancelled', 'skipped', 'abandoned', 'invalidated')),
    host            TEXT,
    pid             INTEGER,
    runner_id       TEXT,
    heartbeat_at_ms INTEGER,
    queued_at_ms    INTEGER NOT NULL,
    started_at_ms   INTEGER,
    finished_at_ms  INTEGER,
    wall_ms         INTEGER,
    peak_rss_bytes  INTEGER,
    error           TEXT,
    log_path        TEXT
);
-- The guarantee that no key is executed twice at once, whatever the runners believe.
CREATE UNIQUE INDEX executions_one_running_per_key ON executions(key) WHERE state = 'running';
CREATE INDEX executions_by_key ON executions(key, state);
CREATE INDEX executions_by_node ON executions(experiment_id, node_id);
CREATE INDEX executions_by_runner ON executions(runner_id, state);

CREATE TABLE artifacts (
    hash          TEXT PRIMARY KEY,
    size_bytes    INTEGER NOT NULL,
    format        TEXT NOT NULL,
    created_at_ms INTEGER NOT NULL
);

CREATE TABLE outputs (
    execution_id  INTEGER NOT NULL REFERENCES executions(id) ON DELETE CASCADE,
    name          TEXT NOT NULL,
    artifact_hash TEXT NOT NULL REFERENCES artifacts(hash),
    PRIMARY KEY (execution_id, name)
);
CREATE INDEX outputs_by_artifact ON outputs(artifact_hash);

CREATE TABLE metrics (
    execution_id INTEGER NOT NULL REFERENCES executions(id) ON DELETE CASCADE,
    name         TEXT NOT NULL,
    value        REAL NOT NULL,
    PRIMARY KEY (execution_id, name)
);

CREATE TABLE series (
    execution_id INTEGER NOT NULL REFERENCES executions(id) ON DELETE CASCADE,
    name         TEXT NOT NULL,
    step         INTEGER NOT NULL,
    value        REAL NOT NULL,
    PRIMARY KEY (execution_id, name, step)
);

CREATE TABLE file_hashes (
    path       TEXT PRIMARY KEY,
    size_bytes INTEGER NOT NULL,
    mtime_ns   INTEGER NOT NULL,
    inode      INTEGER NOT NULL,
    hash       TEXT NOT NULL
);

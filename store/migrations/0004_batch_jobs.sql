-- xslider registry, schema version 4 (both back ends: portable statements): the jobs a batch
-- scheduler (Slurm) holds for nodes, so that a runner that exits and is started again finds
-- the jobs already queued instead of submitting them twice, and can cancel them.
CREATE TABLE batch_jobs (
    experiment_id   BIGINT NOT NULL REFERENCES experiments(id) ON DELETE CASCADE,
    node_id         TEXT NOT NULL,
    scheduler       TEXT NOT NULL,
    job_id          TEXT NOT NULL,
    spec_hash       TEXT NOT NULL,
    build           TEXT NOT NULL,
    submitted_at_ms BIGINT NOT NULL,
    PRIMARY KEY (scheduler, job_id)
);
CREATE INDEX batch_jobs_by_node ON batch_jobs(experiment_id, node_id);

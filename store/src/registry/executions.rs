//! The `executions`, `cache_keys`, `outputs`, `metrics` and `series` tables as runners write
//! them: queueing, claiming a key exactly once, heartbeats, and an execution's end.

use super::*;

impl Registry {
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

    pub(super) fn parse_hash(&self, hex: &str) -> Result<ContentHash, StoreError> {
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
            self.mark_queued_cached(&mut tx, request, now).await?;
            tx.commit().await.map_err(self.db("claiming node"))?;
            return Ok(Claim::AlreadyDone {
                execution_id,
                outputs,
            });
        }
        let mut reclaimed = None;
        if let Some(held) = self.running_lease(&mut tx, request.key).await? {
            if !liveness.is_dead(&held, now) {
                tx.commit().await.map_err(self.db("claiming node"))?;
                return Ok(Claim::HeldBy(held));
            }
            self.abandon(&mut tx, &held, request, now).await?;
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
        let execution_id = self.start_running(&mut tx, request, now).await?;
        tx.commit().await.map_err(self.db("claiming node"))?;
        Ok(Claim::Claimed {
            execution_id,
            reclaimed,
        })
    }

    /// The node's queued execution of this runner, if any, ends as `cached`.
    async fn mark_queued_cached(
        &self,
        tx: &mut AnyConnection,
        request: &ClaimRequest<'_>,
        now: i64,
    ) -> Result<(), StoreError> {
        sqlx::query("UPDATE executions SET state = 'cached', finished_at_ms = $1 WHERE experiment_id = $2 AND node_id = $3 AND runner_id = $4 AND state = 'queued'")
            .bind(now)
            .bind(request.experiment_id)
            .bind(request.node_id)
            .bind(&request.lease.runner_id)
            .execute(&mut *tx)
            .await
            .map_err(self.db("claiming node"))?;
        Ok(())
    }

    /// The running execution of a key and the lease it holds, if one runs.
    async fn running_lease(
        &self,
        tx: &mut AnyConnection,
        key: &str,
    ) -> Result<Option<HeldLease>, StoreError> {
        let running = sqlx::query("SELECT id, host, pid, runner_id, heartbeat_at_ms FROM executions WHERE key = $1 AND state = 'running'")
            .bind(key)
            .fetch_optional(&mut *tx)
            .await
            .map_err(self.db("claiming node"))?;
        Ok(running.map(|row| HeldLease {
            execution_id: row.get(0),
            lease: Lease {
                host: row.get(1),
                pid: row.get::<i64, _>(2) as u32,
                runner_id: row.get(3),
            },
            heartbeat_at_ms: row.get(4),
        }))
    }

    /// A dead runner's execution ends as `abandoned`, saying who reclaimed its lease.
    async fn abandon(
        &self,
        tx: &mut AnyConnection,
        held: &HeldLease,
        request: &ClaimRequest<'_>,
        now: i64,
    ) -> Result<(), StoreError> {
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
        Ok(())
    }

    /// The node's execution starts running under this runner's lease: its queued row where it
    /// has one, else a new row.
    async fn start_running(
        &self,
        tx: &mut AnyConnection,
        request: &ClaimRequest<'_>,
        now: i64,
    ) -> Result<i64, StoreError> {
        let queued: Option<i64> = sqlx::query_scalar(
            "SELECT MIN(id) FROM executions WHERE experiment_id = $1 AND node_id = $2 AND runner_id = $3 AND state = 'queued'",
        )
        .bind(request.experiment_id)
        .bind(request.node_id)
        .bind(&request.lease.runner_id)
        .fetch_one(&mut *tx)
        .await
        .map_err(self.db("claiming node"))?;
        match queued {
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
                Ok(id)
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
            .map_err(self.db("claiming node")),
        }
    }

    pub(super) async fn outputs_of(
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

    pub(super) async fn insert_series(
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
}

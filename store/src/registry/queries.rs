//! What `status`, `runs`, `show` and reports read: progress, executions, a node's current
//! outputs, metrics and series.

use super::*;

impl Registry {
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

    pub(super) async fn read_series(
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
}

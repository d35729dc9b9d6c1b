//! The `experiments`, `nodes` and `seed_groups` tables: what a plan records.

use super::*;

impl Registry {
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

    pub async fn experiment_id(&self, name: &str) -> Result<Option<i64>, StoreError> {
        sqlx::query_scalar("SELECT id FROM experiments WHERE name = $1")
            .bind(name)
            .fetch_optional(&self.pool)
            .await
            .map_err(self.db("looking up experiment"))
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

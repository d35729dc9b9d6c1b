//! The `batch_jobs` table: jobs a batch scheduler holds for nodes.

use super::*;

impl Registry {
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
}

//! The `artifacts` table as `gc` reads and prunes it.

use super::*;

impl Registry {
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
}

//! The `file_hashes` table: the memo of content hashes by file stamp.

use super::*;

impl Registry {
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

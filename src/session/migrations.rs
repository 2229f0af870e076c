//! Versioned schema: step `i` of [`MIGRATIONS`] takes the database from `PRAGMA user_version`
//! `i` to `i + 1`, each in its own transaction, so an interrupted upgrade leaves a consistent
//! older version that the next start finishes. Steps are append-only: never edit a released one.

use rusqlite::Connection;

use super::error::{Result, SessionError};

pub const MIGRATIONS: &[&str] = &[
    // 1: sessions and their frames. Boxes and edges are JSON arrays: a report reads them whole,
    // and no query filters on them. No pixels, by design (privacy; the report needs none).
    "CREATE TABLE sessions (
         id            TEXT PRIMARY KEY NOT NULL,
         created_ms    INTEGER NOT NULL,
         last_frame_ms INTEGER NOT NULL,
         model_name    TEXT,
         weights_hash  TEXT
     );
     CREATE TABLE frames (
         id          INTEGER PRIMARY KEY AUTOINCREMENT,
         session_id  TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
         seq         INTEGER,
         received_ms INTEGER NOT NULL,
         time_ms     REAL,
         status      TEXT NOT NULL CHECK (status IN ('processed', 'dropped', 'rejected')),
         reason      TEXT,
         caption     TEXT,
         boxes       TEXT NOT NULL DEFAULT '[]',
         edges       TEXT NOT NULL DEFAULT '[]',
         total_ms    REAL
     );
     CREATE INDEX frames_by_session ON frames(session_id, id);
     CREATE INDEX sessions_by_last_frame ON sessions(last_frame_ms);",
    // 2: per-session counters, kept in the insert transaction, so listing sessions reads one
    // row each instead of counting their frames; backfilled from the frames already stored.
    "ALTER TABLE sessions ADD COLUMN frames_processed INTEGER NOT NULL DEFAULT 0;
     ALTER TABLE sessions ADD COLUMN frames_dropped INTEGER NOT NULL DEFAULT 0;
     ALTER TABLE sessions ADD COLUMN frames_rejected INTEGER NOT NULL DEFAULT 0;
     UPDATE sessions SET
         frames_processed = (SELECT COUNT(*) FROM frames f WHERE f.session_id = sessions.id AND f.status = 'processed'),
         frames_dropped   = (SELECT COUNT(*) FROM frames f WHERE f.session_id = sessions.id AND f.status = 'dropped'),
         frames_rejected  = (SELECT COUNT(*) FROM frames f WHERE f.session_id = sessions.id AND f.status = 'rejected');",
];

/// The version this build writes.
pub fn latest() -> i64 {
    MIGRATIONS.len() as i64
}

pub fn version(conn: &Connection, location: &str) -> Result<i64> {
    conn.query_row("PRAGMA user_version", [], |r| r.get(0)).map_err(|source| SessionError::Sqlite { location: location.into(), source })
}

/// Bring the database to the latest version; returns the version it had.
pub fn migrate(conn: &mut Connection, location: &str) -> Result<i64> {
    migrate_to(conn, location, latest())
}

/// Apply the steps up to `target` (tests use it to make an old database).
pub fn migrate_to(conn: &mut Connection, location: &str, target: i64) -> Result<i64> {
    let found = version(conn, location)?;
    if found > latest() {
        return Err(SessionError::SchemaTooNew { location: location.into(), found, supported: latest() });
    }
    for v in found..target.min(latest()) {
        let mut step = || -> rusqlite::Result<()> {
            let tx = conn.transaction()?;
            tx.execute_batch(MIGRATIONS[v as usize])?;
            tx.pragma_update(None, "user_version", v + 1)?;
            tx.commit()
        };
        step().map_err(|source| SessionError::Migration { location: location.into(), version: v + 1, source })?;
        tracing::info!(database = location, version = v + 1, "session database migrated");
    }
    Ok(found)
}

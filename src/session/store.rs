//! The SQLite file (`<data-dir>/sessions.sqlite3`, WAL mode) or, without a data dir, an
//! in-memory database with the same schema and queries. Every call blocks: the server calls
//! the writes from the writer thread (`writer.rs`) and the reads from `spawn_blocking`.
//!
//! Durability: WAL with `synchronous=NORMAL`, so a committed frame survives the process being
//! killed (it is in the WAL file); only an OS crash or power loss can lose the last commits.
//! `secure_delete` overwrites deleted rows, and a session delete checkpoints the WAL, so a
//! deleted session does not linger in free pages or the log.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};
use std::time::Duration;

use rusqlite::{params, Connection, OpenFlags, OptionalExtension};
use serde::Serialize;

use super::error::{Result, SessionError};
use super::migrations;
use super::record::{FrameRecord, FrameStatus, StoredFrame};
use crate::protocol::ModelRef;

/// The database file inside a data directory.
pub const DB_FILE: &str = "sessions.sqlite3";

/// How long a connection waits for another one's lock before failing.
const BUSY_TIMEOUT: Duration = Duration::from_secs(5);

/// The server's connection keeps at most this many KiB of database pages cached (SQLite's
/// default is 2 MB). It appends frames and reads a session's rows once for a report, so a page
/// is rarely wanted twice. With the default, `serve` still grew 1.5 MiB from 1,000 to 10,000
/// frames; capped, −0.5 to +0.5 (docs/PERFORMANCE.md, log entry 82). The OS caches the file.
const PAGE_CACHE_KIB: u32 = 256;

/// A session's row: identity, times and counters.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StoredSession {
    pub id: String,
    /// First stored frame, Unix ms.
    pub created_ms: i64,
    /// Latest stored frame (receive time), Unix ms.
    pub last_frame_ms: i64,
    pub frames_processed: u64,
    pub frames_dropped: u64,
    pub frames_rejected: u64,
    /// The model that answered its latest processed frame.
    pub model: Option<ModelRef>,
}

/// One frame to insert.
#[derive(Debug, Clone)]
pub struct NewFrame {
    pub session: String,
    pub frame: FrameRecord,
    /// Kept per session (the latest), not per frame.
    pub model: Option<ModelRef>,
}

enum Location {
    File(PathBuf),
    Memory,
}

pub struct Store {
    location: Location,
    /// Writes (and, in memory, reads too: a private in-memory database has one connection).
    conn: Mutex<Connection>,
}

/// A connection to read with: a fresh read-only one on a file (WAL readers never wait for the
/// writer), the one connection in memory.
enum Reader<'a> {
    Own(Connection),
    Shared(MutexGuard<'a, Connection>),
}

impl std::ops::Deref for Reader<'_> {
    type Target = Connection;
    fn deref(&self) -> &Connection {
        match self {
            Reader::Own(c) => c,
            Reader::Shared(g) => g,
        }
    }
}

impl Store {
    /// The server's store: `dir` (created if missing) holds the database, created and
    /// migrated as needed.
    pub fn open_dir(dir: &Path) -> Result<Store> {
        std::fs::create_dir_all(dir).map_err(|source| SessionError::CreateDir { path: dir.to_path_buf(), source })?;
        Self::open_file(&dir.join(DB_FILE))
    }

    /// An existing store only (the offline `report` command): a missing directory or database
    /// is an error naming it rather than a new empty database.
    pub fn open_existing_dir(dir: &Path) -> Result<Store> {
        if !dir.is_dir() {
            return Err(SessionError::DataDirMissing(dir.to_path_buf()));
        }
        let path = dir.join(DB_FILE);
        if !path.is_file() {
            return Err(SessionError::DatabaseMissing(path));
        }
        Self::open_file(&path)
    }

    pub fn open_file(path: &Path) -> Result<Store> {
        let location = path.display().to_string();
        let sql = |source| SessionError::Sqlite { location: location.clone(), source };
        let conn = Connection::open(path).map_err(sql)?;
        conn.busy_timeout(BUSY_TIMEOUT).map_err(sql)?;
        let mode: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0)).map_err(sql)?;
        if !mode.eq_ignore_ascii_case("wal") {
            tracing::warn!(database = %location, mode, "session database is not in WAL mode");
        }
        conn.execute_batch(&format!("PRAGMA synchronous = NORMAL; PRAGMA cache_size = -{PAGE_CACHE_KIB};")).map_err(sql)?;
        Self::finish_open(Location::File(path.to_path_buf()), conn)
    }

    /// No data dir: the same store, gone when the process ends.
    pub fn in_memory() -> Result<Store> {
        let conn = Connection::open_in_memory().map_err(|source| SessionError::Sqlite { location: ":memory:".into(), source })?;
        Self::finish_open(Location::Memory, conn)
    }

    fn finish_open(location: Location, mut conn: Connection) -> Result<Store> {
        let name = location_name(&location);
        conn.execute_batch("PRAGMA foreign_keys = ON; PRAGMA secure_delete = ON;")
            .map_err(|source| SessionError::Sqlite { location: name.clone(), source })?;
        migrations::migrate(&mut conn, &name)?;
        Ok(Store { location, conn: Mutex::new(conn) })
    }

    /// The file path, or `:memory:`.
    pub fn location(&self) -> String {
        location_name(&self.location)
    }

    pub fn is_persistent(&self) -> bool {
        matches!(self.location, Location::File(_))
    }

    fn sql(&self) -> impl Fn(rusqlite::Error) -> SessionError + '_ {
        move |source| SessionError::Sqlite { location: self.location(), source }
    }

    fn writer(&self) -> MutexGuard<'_, Connection> {
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn reader(&self) -> Result<Reader<'_>> {
        match &self.location {
            Location::Memory => Ok(Reader::Shared(self.writer())),
            Location::File(path) => {
                let flags = OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX | OpenFlags::SQLITE_OPEN_URI;
                let conn = Connection::open_with_flags(path, flags).map_err(self.sql())?;
                conn.busy_timeout(BUSY_TIMEOUT).map_err(self.sql())?;
                Ok(Reader::Own(conn))
            }
        }
    }

    /// Insert frames (creating their sessions) in one transaction: all or none.
    pub fn insert(&self, batch: &[NewFrame]) -> Result<()> {
        let mut conn = self.writer();
        let tx = conn.transaction().map_err(self.sql())?;
        {
            let mut upsert = tx
                .prepare_cached(
                    "INSERT INTO sessions (id, created_ms, last_frame_ms, model_name, weights_hash,
                                           frames_processed, frames_dropped, frames_rejected)
                     VALUES (?1, ?2, ?2, ?3, ?4, ?5, ?6, ?7)
                     ON CONFLICT(id) DO UPDATE SET
                         last_frame_ms = max(last_frame_ms, excluded.last_frame_ms),
                         created_ms = min(created_ms, excluded.created_ms),
                         model_name = coalesce(excluded.model_name, model_name),
                         weights_hash = coalesce(excluded.weights_hash, weights_hash),
                         frames_processed = frames_processed + excluded.frames_processed,
                         frames_dropped = frames_dropped + excluded.frames_dropped,
                         frames_rejected = frames_rejected + excluded.frames_rejected",
                )
                .map_err(self.sql())?;
            let mut insert = tx
                .prepare_cached(
                    "INSERT INTO frames (session_id, seq, received_ms, time_ms, status, reason, caption, boxes, edges, total_ms)
                     VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10)",
                )
                .map_err(self.sql())?;
            for n in batch {
                let f = &n.frame;
                let is = |s: FrameStatus| i64::from(f.status == s);
                upsert
                    .execute(params![
                        n.session,
                        f.received_ms,
                        n.model.as_ref().map(|m| &m.name),
                        n.model.as_ref().map(|m| &m.weights_hash),
                        is(FrameStatus::Processed),
                        is(FrameStatus::Dropped),
                        is(FrameStatus::Rejected),
                    ])
                    .map_err(self.sql())?;
                let boxes = serde_json::to_string(&f.boxes).expect("boxes serialise");
                let edges = serde_json::to_string(&f.edges).expect("edges serialise");
                insert
                    .execute(params![
                        n.session,
                        f.seq,
                        f.received_ms,
                        f.time_ms,
                        f.status.as_str(),
                        f.reason,
                        f.caption,
                        boxes,
                        edges,
                        f.total_ms
                    ])
                    .map_err(self.sql())?;
            }
        }
        tx.commit().map_err(self.sql())
    }

    /// Every stored session, most recent first.
    pub fn sessions(&self) -> Result<Vec<StoredSession>> {
        let conn = self.reader()?;
        let mut stmt = conn.prepare(&format!("{SESSION_COLUMNS} ORDER BY last_frame_ms DESC, id")).map_err(self.sql())?;
        let rows = stmt.query_map([], session_row).map_err(self.sql())?;
        rows.collect::<rusqlite::Result<Vec<_>>>().map_err(self.sql())
    }

    pub fn session(&self, id: &str) -> Result<Option<StoredSession>> {
        let conn = self.reader()?;
        conn.query_row(&format!("{SESSION_COLUMNS} WHERE id = ?1"), [id], session_row).optional().map_err(self.sql())
    }

    /// Frames of a session in insertion order, `limit` of them after skipping `offset`.
    pub fn frames(&self, id: &str, offset: u64, limit: u64) -> Result<Vec<StoredFrame>> {
        let conn = self.reader()?;
        let mut stmt = conn
            .prepare_cached(
                "SELECT id, seq, received_ms, time_ms, status, reason, caption, boxes, edges, total_ms
                 FROM frames WHERE session_id = ?1 ORDER BY id LIMIT ?2 OFFSET ?3",
            )
            .map_err(self.sql())?;
        let limit = i64::try_from(limit).unwrap_or(i64::MAX);
        let offset = i64::try_from(offset).unwrap_or(i64::MAX);
        let rows = stmt.query_map(params![id, limit, offset], raw_frame_row).map_err(self.sql())?;
        let mut out = Vec::new();
        for row in rows {
            out.push(self.decode_frame(id, row.map_err(self.sql())?)?);
        }
        Ok(out)
    }

    /// All frames of a session (for its report).
    pub fn all_frames(&self, id: &str) -> Result<Vec<StoredFrame>> {
        self.frames(id, 0, u64::MAX)
    }

    fn decode_frame(&self, session: &str, r: RawFrame) -> Result<StoredFrame> {
        let corrupt = |column: &'static str, message: String| SessionError::CorruptRow {
            location: self.location(),
            session: session.to_string(),
            frame_id: r.id,
            column,
            message,
        };
        let status = FrameStatus::parse(&r.status).ok_or_else(|| corrupt("status", format!("unknown status {:?}", r.status)))?;
        let boxes = serde_json::from_str(&r.boxes).map_err(|e| corrupt("boxes", e.to_string()))?;
        let edges = serde_json::from_str(&r.edges).map_err(|e| corrupt("edges", e.to_string()))?;
        Ok(StoredFrame {
            id: r.id,
            frame: FrameRecord {
                seq: r.seq,
                received_ms: r.received_ms,
                time_ms: r.time_ms,
                status,
                reason: r.reason,
                caption: r.caption,
                boxes,
                edges,
                total_ms: r.total_ms,
            },
        })
    }

    /// Remove a session and every frame of it; returns how many frames went.
    pub fn delete_session(&self, id: &str) -> Result<u64> {
        let deleted = {
            let mut conn = self.writer();
            let tx = conn.transaction().map_err(self.sql())?;
            let frames = tx.execute("DELETE FROM frames WHERE session_id = ?1", [id]).map_err(self.sql())?;
            let sessions = tx.execute("DELETE FROM sessions WHERE id = ?1", [id]).map_err(self.sql())?;
            tx.commit().map_err(self.sql())?;
            if sessions == 0 {
                return Err(SessionError::NotFound(id.to_string()));
            }
            frames as u64
        };
        self.checkpoint();
        Ok(deleted)
    }

    /// Remove every session whose latest frame is older than `cutoff_ms`; returns their ids.
    pub fn delete_older_than(&self, cutoff_ms: i64) -> Result<Vec<String>> {
        let ids: Vec<String> = {
            let mut conn = self.writer();
            let tx = conn.transaction().map_err(self.sql())?;
            let ids = {
                let mut stmt = tx.prepare("SELECT id FROM sessions WHERE last_frame_ms < ?1").map_err(self.sql())?;
                let rows = stmt.query_map([cutoff_ms], |r| r.get::<_, String>(0)).map_err(self.sql())?;
                rows.collect::<rusqlite::Result<Vec<_>>>().map_err(self.sql())?
            };
            for id in &ids {
                tx.execute("DELETE FROM frames WHERE session_id = ?1", [id]).map_err(self.sql())?;
                tx.execute("DELETE FROM sessions WHERE id = ?1", [id]).map_err(self.sql())?;
            }
            tx.commit().map_err(self.sql())?;
            ids
        };
        if !ids.is_empty() {
            self.checkpoint();
        }
        Ok(ids)
    }

    /// Fold the WAL into the database and truncate it, so deleted rows leave the log too.
    /// Best effort: a reader in the middle of a query can keep part of the log alive.
    fn checkpoint(&self) {
        if self.is_persistent() {
            let conn = self.writer();
            if let Err(e) = conn.query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |_| Ok(())) {
                tracing::warn!(database = %self.location(), "WAL checkpoint after a delete failed: {e}");
            }
        }
    }
}

fn location_name(l: &Location) -> String {
    match l {
        Location::File(p) => p.display().to_string(),
        Location::Memory => ":memory:".to_string(),
    }
}

const SESSION_COLUMNS: &str =
    "SELECT id, created_ms, last_frame_ms, frames_processed, frames_dropped, frames_rejected, model_name, weights_hash FROM sessions";

fn session_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<StoredSession> {
    let name: Option<String> = r.get(6)?;
    let hash: Option<String> = r.get(7)?;
    Ok(StoredSession {
        id: r.get(0)?,
        created_ms: r.get(1)?,
        last_frame_ms: r.get(2)?,
        frames_processed: r.get::<_, i64>(3)? as u64,
        frames_dropped: r.get::<_, i64>(4)? as u64,
        frames_rejected: r.get::<_, i64>(5)? as u64,
        model: name.map(|name| ModelRef { name, weights_hash: hash.unwrap_or_default() }),
    })
}

struct RawFrame {
    id: i64,
    seq: Option<i64>,
    received_ms: i64,
    time_ms: Option<f64>,
    status: String,
    reason: Option<String>,
    caption: Option<String>,
    boxes: String,
    edges: String,
    total_ms: Option<f64>,
}

fn raw_frame_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<RawFrame> {
    Ok(RawFrame {
        id: r.get(0)?,
        seq: r.get(1)?,
        received_ms: r.get(2)?,
        time_ms: r.get(3)?,
        status: r.get(4)?,
        reason: r.get(5)?,
        caption: r.get(6)?,
        boxes: r.get(7)?,
        edges: r.get(8)?,
        total_ms: r.get(9)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cap is set on the server's file connection (SQLite reports a KiB limit as negative).
    #[test]
    fn the_file_store_caps_its_page_cache() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open_dir(dir.path()).unwrap();
        let pages: i64 = store.writer().query_row("PRAGMA cache_size", [], |r| r.get(0)).unwrap();
        assert_eq!(pages, -i64::from(PAGE_CACHE_KIB));
    }
}

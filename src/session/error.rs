//! What can go wrong with the session store, each naming the file or session concerned.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("data directory {0} does not exist")]
    DataDirMissing(PathBuf),
    #[error("no session database at {0} (has a server with this --data-dir stored any session yet?)")]
    DatabaseMissing(PathBuf),
    #[error("creating data directory {path}: {source}")]
    CreateDir { path: PathBuf, source: std::io::Error },
    #[error("session database {location}: {source}")]
    Sqlite { location: String, source: rusqlite::Error },
    #[error(
        "session database {location} has schema version {found}, newer than this surgscene understands ({supported}); upgrade surgscene"
    )]
    SchemaTooNew { location: String, found: i64, supported: i64 },
    #[error("session database {location}: migration to version {version} failed: {source}")]
    Migration { location: String, version: i64, source: rusqlite::Error },
    #[error("session database {location}: frame {frame_id} of session {session:?} has an unreadable {column}: {message}")]
    CorruptRow { location: String, session: String, frame_id: i64, column: &'static str, message: String },
    #[error("no session {0:?}")]
    NotFound(String),
    #[error("storing the frame failed: {0}")]
    WriteFailed(String),
    #[error("the session writer has stopped")]
    WriterStopped,
}

pub type Result<T> = std::result::Result<T, SessionError>;

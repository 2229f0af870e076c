//! `--retain-days N`: sessions whose latest frame is older than N days are deleted (every row),
//! at start-up and then every [`RETENTION_PERIOD`]. Without it sessions are kept until deleted.

use std::sync::Arc;
use std::time::Duration;

use super::time::unix_ms_now;
use super::SessionLog;

pub const RETENTION_PERIOD: Duration = Duration::from_secs(3600);

const DAY_MS: i64 = 86_400_000;

/// Latest-frame times before this are past retention.
pub fn cutoff_ms(now_ms: i64, days: u32) -> i64 {
    now_ms - i64::from(days) * DAY_MS
}

/// Apply retention once; logs what went.
pub async fn apply(log: &SessionLog, days: u32) -> super::error::Result<Vec<String>> {
    let gone = log.delete_older_than(cutoff_ms(unix_ms_now(), days)).await?;
    if !gone.is_empty() {
        tracing::info!(sessions = gone.len(), days, "retention deleted sessions");
    }
    Ok(gone)
}

/// Apply retention every period from now on (the start-up pass is [`apply`], awaited before
/// serving), until the task is aborted or the store closes.
pub fn spawn(log: Arc<SessionLog>, days: u32) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut every = tokio::time::interval_at(tokio::time::Instant::now() + RETENTION_PERIOD, RETENTION_PERIOD);
        loop {
            every.tick().await;
            if let Err(e) = apply(&log, days).await {
                tracing::error!("retention failed: {e}");
                if matches!(e, super::error::SessionError::WriterStopped) {
                    return;
                }
            }
        }
    })
}

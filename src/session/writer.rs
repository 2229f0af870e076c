//! The one thread that writes to the store, fed by a channel, so the async runtime never waits
//! on SQLite. It takes whatever has queued up (up to [`MAX_BATCH`] frames) into one transaction,
//! then acknowledges each frame.
//!
//! Durability contract: the server sends a frame's answer only after the writer has
//! acknowledged its commit (`server::pipeline::Origin::persist_answer`), i.e. each answered
//! frame is written *before* its answer is sent. So every answer a client has received is on
//! disk; a crash loses only frames still in flight, which were never answered. The cost is one
//! commit on each answer's path (batched with whatever else is queued; WAL, no fsync): about
//! 0.3 ms per frame committed one by one (`tests/sessions.rs`, `a_single_frame_commit_is_cheap`).
//! Deletes and retention go through the same queue, after every frame queued before them.

use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use tokio::sync::oneshot;

use super::error::{Result, SessionError};
use super::store::{NewFrame, Store};

/// Most frames per transaction: bounds how long one commit holds the write lock.
pub const MAX_BATCH: usize = 512;

enum Command {
    /// Boxed: a frame is large next to the other commands.
    Insert(Box<NewFrame>, oneshot::Sender<Result<()>>),
    Delete(String, oneshot::Sender<Result<u64>>),
    Retain(i64, oneshot::Sender<Result<Vec<String>>>),
}

pub struct Writer {
    tx: Mutex<Option<mpsc::Sender<Command>>>,
    thread: Mutex<Option<JoinHandle<()>>>,
}

impl Writer {
    pub fn start(store: Arc<Store>) -> std::io::Result<Writer> {
        let (tx, rx) = mpsc::channel();
        let thread = std::thread::Builder::new().name("session-writer".into()).spawn(move || run(&store, rx))?;
        Ok(Writer { tx: Mutex::new(Some(tx)), thread: Mutex::new(Some(thread)) })
    }

    fn send(&self, cmd: Command) -> bool {
        let tx = self.tx.lock().unwrap_or_else(|p| p.into_inner());
        tx.as_ref().is_some_and(|tx| tx.send(cmd).is_ok())
    }

    /// Queue a frame; resolves once it is committed.
    pub async fn insert(&self, frame: NewFrame) -> Result<()> {
        let (done, rx) = oneshot::channel();
        if !self.send(Command::Insert(Box::new(frame), done)) {
            return Err(SessionError::WriterStopped);
        }
        rx.await.unwrap_or(Err(SessionError::WriterStopped))
    }

    pub async fn delete(&self, session: String) -> Result<u64> {
        let (done, rx) = oneshot::channel();
        if !self.send(Command::Delete(session, done)) {
            return Err(SessionError::WriterStopped);
        }
        rx.await.unwrap_or(Err(SessionError::WriterStopped))
    }

    pub async fn retain(&self, cutoff_ms: i64) -> Result<Vec<String>> {
        let (done, rx) = oneshot::channel();
        if !self.send(Command::Retain(cutoff_ms, done)) {
            return Err(SessionError::WriterStopped);
        }
        rx.await.unwrap_or(Err(SessionError::WriterStopped))
    }

    /// Stop taking work, commit what is queued, and wait for the thread (blocking).
    pub fn close(&self) {
        drop(self.tx.lock().unwrap_or_else(|p| p.into_inner()).take());
        if let Some(t) = self.thread.lock().unwrap_or_else(|p| p.into_inner()).take() {
            let _ = t.join();
        }
    }
}

impl Drop for Writer {
    fn drop(&mut self) {
        self.close();
    }
}

fn run(store: &Store, rx: mpsc::Receiver<Command>) {
    let mut pending: Option<Command> = None;
    loop {
        let first = match pending.take() {
            Some(c) => c,
            None => match rx.recv() {
                Ok(c) => c,
                Err(_) => return,
            },
        };
        match first {
            Command::Insert(frame, done) => {
                let mut frames = vec![*frame];
                let mut acks = vec![done];
                while frames.len() < MAX_BATCH {
                    match rx.try_recv() {
                        Ok(Command::Insert(f, d)) => {
                            frames.push(*f);
                            acks.push(d);
                        }
                        Ok(other) => {
                            pending = Some(other);
                            break;
                        }
                        Err(_) => break,
                    }
                }
                match store.insert(&frames) {
                    Ok(()) => acks.into_iter().for_each(|a| {
                        let _ = a.send(Ok(()));
                    }),
                    Err(e) => {
                        tracing::error!(frames = frames.len(), "storing session frames failed: {e}");
                        let text = e.to_string();
                        for a in acks {
                            let _ = a.send(Err(SessionError::WriteFailed(text.clone())));
                        }
                    }
                }
            }
            Command::Delete(id, done) => {
                let _ = done.send(store.delete_session(&id));
            }
            Command::Retain(cutoff, done) => {
                let _ = done.send(store.delete_older_than(cutoff));
            }
        }
    }
}

//! Changes announced between the server processes (replicas) that share one PostgreSQL
//! database: each replica publishes its graph changes and finished jobs with `NOTIFY` on
//! [`CHANNEL`] and re-broadcasts what the others publish (`LISTEN`) to its own watchers, so a
//! `WatchGraph` stream or a synchronous `Register` on one replica sees what another did.
//!
//! On SQLite (one process) nothing is announced. Notifications are a wake-up, not the record:
//! a watcher re-reads the graph from the database on every event, and a waiter re-reads its
//! job, so a lost notification delays an event (until the next one, or a waiter's timeout) but
//! never changes what is read.

use std::sync::Mutex;

use serde::{Deserialize, Serialize};
use tokio::sync::mpsc;

use super::{App, ChangeKind, GraphChange};

/// The PostgreSQL notification channel.
pub const CHANNEL: &str = "colabsfm_events";

/// One announcement (the notification's JSON payload).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
enum Note {
    Graph {
        replica: String,
        tenant_id: String,
        kind: String,
        map_id: String,
        registration_id: String,
    },
    JobFinished {
        replica: String,
        job_id: String,
    },
}

/// This replica's side of the exchange.
pub struct Peers {
    /// Random id of this process: its own notifications come back to it and are skipped.
    replica: String,
    /// `None` on SQLite: nothing to announce to.
    outbox: Option<mpsc::UnboundedSender<String>>,
    inbox: Mutex<Option<mpsc::UnboundedReceiver<String>>>,
}

impl Peers {
    /// Peers of a store: announcing only when `shared` (PostgreSQL).
    pub fn new(shared: bool) -> Self {
        let (outbox, inbox) = match shared {
            true => {
                let (tx, rx) = mpsc::unbounded_channel();
                (Some(tx), Some(rx))
            }
            false => (None, None),
        };
        Self {
            replica: format!("{:016x}", rand::random::<u64>()),
            outbox,
            inbox: Mutex::new(inbox),
        }
    }

    fn send(&self, note: Note) {
        if let Some(tx) = &self.outbox {
            if let Ok(json) = serde_json::to_string(&note) {
                let _ = tx.send(json);
            }
        }
    }

    /// Announces a graph change made here.
    pub fn graph_changed(&self, c: &GraphChange) {
        self.send(Note::Graph {
            replica: self.replica.clone(),
            tenant_id: c.tenant_id.clone(),
            kind: c.kind.as_str().to_string(),
            map_id: c.map_id.clone(),
            registration_id: c.registration_id.clone(),
        });
    }

    /// Announces a job this replica's workers finished.
    pub fn job_finished(&self, job_id: &str) {
        self.send(Note::JobFinished {
            replica: self.replica.clone(),
            job_id: job_id.to_string(),
        });
    }
}

/// Starts the two tasks of a shared store (none on SQLite): one sends this replica's
/// announcements in order, one listens for the others' and broadcasts them here. Both end at
/// shutdown.
pub async fn start(app: &App) -> Result<(), crate::store::StoreError> {
    let inbox = app.peers.inbox.lock().ok().and_then(|mut i| i.take());
    let Some(mut inbox) = inbox else {
        return Ok(());
    };
    let Some(mut listener) = app.store.listener(CHANNEL).await? else {
        return Ok(());
    };
    let sender = app.clone();
    tokio::spawn(async move {
        while let Some(payload) = inbox.recv().await {
            if let Err(e) = sender.store.announce(CHANNEL, &payload).await {
                tracing::warn!(error = %e, "cannot announce a change to the other replicas");
            }
        }
    });
    let app = app.clone();
    tokio::spawn(async move {
        loop {
            let received = tokio::select! {
                r = listener.recv() => r,
                _ = app.shutdown_started() => break,
            };
            match received {
                Ok(n) => receive(&app, n.payload()),
                // The listener reconnects by itself on the next call; changes missed meanwhile
                // are read by the next event.
                Err(e) => {
                    tracing::warn!(error = %e, "lost the replicas' notifications; reconnecting");
                    tokio::time::sleep(std::time::Duration::from_secs(1)).await;
                }
            }
        }
    });
    Ok(())
}

/// Broadcasts another replica's announcement to this replica's watchers and waiters.
fn receive(app: &App, payload: &str) {
    let note = match serde_json::from_str::<Note>(payload) {
        Ok(n) => n,
        Err(e) => {
            tracing::warn!(error = %e, "ignoring a malformed notification");
            return;
        }
    };
    match note {
        Note::Graph { replica, .. } | Note::JobFinished { replica, .. }
            if replica == app.peers.replica => {}
        Note::Graph {
            tenant_id,
            kind,
            map_id,
            registration_id,
            ..
        } => {
            let Some(kind) = ChangeKind::parse(&kind) else {
                tracing::warn!(kind, "ignoring a notification of an unknown change");
                return;
            };
            let _ = app.changes.send(GraphChange {
                tenant_id,
                kind,
                map_id,
                registration_id,
            });
        }
        Note::JobFinished { job_id, .. } => {
            let _ = app.job_finished.send(job_id);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn notes_round_trip_as_tagged_json() {
        let n = Note::JobFinished {
            replica: "r".into(),
            job_id: "job_1".into(),
        };
        let json = serde_json::to_string(&n).unwrap();
        assert_eq!(
            json,
            r#"{"type":"job_finished","replica":"r","job_id":"job_1"}"#
        );
        assert_eq!(serde_json::from_str::<Note>(&json).unwrap(), n);
        assert!(serde_json::from_str::<Note>(r#"{"type":"other"}"#).is_err());
    }

    #[test]
    fn nothing_is_queued_without_a_shared_store() {
        let p = Peers::new(false);
        p.job_finished("job_1");
        assert!(p.inbox.lock().unwrap().is_none());
        let p = Peers::new(true);
        p.job_finished("job_1");
        let mut inbox = p.inbox.lock().unwrap().take().unwrap();
        assert!(inbox.try_recv().unwrap().contains("job_1"));
    }
}

//! Ingest's long-lived tasks each serve every robot: the dispatch loops, the
//! liveliness loop and the periodic backfill. A panic while handling one message or
//! one run would end such a task, and with it ingest for the whole fleet, silently.
//! [`caught`] runs one unit of work with the panic caught: logged, counted in
//! `ingest_panics{task}`, and the task goes on with the next.

use std::future::Future;
use std::panic::AssertUnwindSafe;

use futures_util::FutureExt;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tracing::error;

use crate::metrics::Metrics;

/// Awaits `work`, catching a panic in it: logged with `what()` (called only then)
/// and counted under `task`.
///
/// Unwind safety: the state `work` touches is behind poison-tolerant locks and
/// atomic counters, and the message it was handling is refused either way.
pub async fn caught<F>(
    metrics: &Metrics,
    task: &'static str,
    what: impl FnOnce() -> String,
    work: F,
) where
    F: Future<Output = ()>,
{
    if let Err(panic) = AssertUnwindSafe(work).catch_unwind().await {
        let message = panic
            .downcast_ref::<&str>()
            .map(|s| (*s).to_owned())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic without a message".to_owned());
        error!(task, what = %what(), panic = %message, "ingest work panicked; dropped it and going on (a shore bug: please report it)");
        metrics
            .ingest_panics
            .get_or_create(&vec![("task", task.to_owned())])
            .inc();
    }
}

/// Hands each item of `queue` to `handle`, in order, until `stop` or the queue
/// closes; a panic in one is [`caught`] and the next is handled. `describe` names
/// the item for that log line: something cheap to take on every item (it is
/// formatted only after a panic).
pub async fn each<T, D, F, Fut>(
    mut queue: mpsc::Receiver<T>,
    stop: &CancellationToken,
    metrics: &Metrics,
    task: &'static str,
    describe: impl Fn(&T) -> D,
    mut handle: F,
) where
    D: std::fmt::Display,
    F: FnMut(T) -> Fut,
    Fut: Future<Output = ()>,
{
    loop {
        tokio::select! {
            _ = stop.cancelled() => break,
            item = queue.recv() => match item {
                Some(item) => {
                    let what = describe(&item);
                    caught(metrics, task, || what.to_string(), handle(item)).await;
                }
                None => break,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use super::*;

    #[tokio::test]
    async fn a_panic_on_one_item_is_counted_and_the_next_is_handled() {
        let metrics = Metrics::new();
        let (send, queue) = mpsc::channel(8);
        for item in [1u32, 2, 3, 2, 4] {
            send.send(item).await.unwrap();
        }
        drop(send);
        let handled = Arc::new(Mutex::new(Vec::new()));
        each(
            queue,
            &CancellationToken::new(),
            &metrics,
            "test",
            |item| *item,
            |item| {
                let handled = handled.clone();
                async move {
                    assert_ne!(item, 2, "item 2 is poison");
                    handled.lock().unwrap().push(item);
                }
            },
        )
        .await;
        assert_eq!(*handled.lock().unwrap(), [1, 3, 4]);
        assert!(
            metrics
                .render()
                .contains(r#"seatrack_shore_ingest_panics_total{task="test"} 2"#),
            "{}",
            metrics.render()
        );
    }

    #[tokio::test]
    async fn work_without_a_panic_is_not_counted() {
        let metrics = Metrics::new();
        caught(&metrics, "test", String::new, async {}).await;
        assert!(!metrics.render().contains("ingest_panics_total{"));
    }
}

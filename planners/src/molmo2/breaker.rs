//! The Molmo2 client's circuit breaker: after `http.breaker_failures` calls in a row fail
//! on the transport (refused, timed out, 429 or 5xx after their retries), the server is
//! taken as down and further calls fail at once (`planner-unavailable`) instead of
//! spending every retry on every step. While open, a background probe asks the server's
//! `GET <base>/v1/models` every `http.breaker_probe_s`; the first HTTP answer below 500
//! closes the breaker, and the next call goes out as usual. Written here rather than
//! taken from a crate: the few breaker crates are tied to their own retry or tower
//! stacks, and this one needs the planner's own failure classes and probe.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// A change of the breaker's state, for the record and the log.
#[derive(Debug, Clone, PartialEq)]
pub enum Transition {
    /// `failures` calls in a row failed on the transport: calls now fail at once.
    Opened { failures: u32, last_error: String },
    /// A probe got an answer: calls go out again.
    Closed { open_for_s: f64 },
}

impl Transition {
    /// One line for the exchange record.
    pub fn describe(&self) -> String {
        match self {
            Self::Opened { failures, last_error } => {
                format!("opened after {failures} calls in a row failed on the transport (last: {last_error})")
            }
            Self::Closed { open_for_s } => format!("closed: the server answered a probe after {open_for_s:.1} s"),
        }
    }
}

#[derive(Debug)]
enum State {
    Closed { failures: u32 },
    Open { since: Instant },
}

#[derive(Debug)]
struct Inner {
    state: State,
    /// Transitions not yet written into an exchange record.
    unreported: Vec<Transition>,
}

/// Shared by every clone of one client (one planner, several workers).
#[derive(Debug, Clone)]
pub struct Breaker {
    shared: Arc<Shared>,
}

#[derive(Debug)]
struct Shared {
    inner: Mutex<Inner>,
    /// 0: never opens.
    failures_to_open: u32,
    probe_every: Duration,
}

/// Whether a call may go out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Admit {
    Go,
    /// Open for this long: fail at once.
    FailFast {
        open_for_s: f64,
    },
}

/// What the background probe holds: it stops when the client is gone.
#[derive(Debug, Clone)]
pub struct WeakBreaker(std::sync::Weak<Shared>);

impl WeakBreaker {
    pub fn upgrade(&self) -> Option<Breaker> {
        self.0.upgrade().map(|shared| Breaker { shared })
    }
}

impl Breaker {
    pub fn new(failures_to_open: u32, probe_every_s: f64) -> Self {
        let inner = Mutex::new(Inner { state: State::Closed { failures: 0 }, unreported: Vec::new() });
        let probe_every = Duration::from_secs_f64(probe_every_s.max(1e-3));
        Self { shared: Arc::new(Shared { inner, failures_to_open, probe_every }) }
    }

    pub fn probe_every(&self) -> Duration {
        self.shared.probe_every
    }

    pub fn downgrade(&self) -> WeakBreaker {
        WeakBreaker(Arc::downgrade(&self.shared))
    }

    pub fn admit(&self) -> Admit {
        let Ok(inner) = self.shared.inner.lock() else { return Admit::Go };
        match &inner.state {
            State::Closed { .. } => Admit::Go,
            State::Open { since } => Admit::FailFast { open_for_s: since.elapsed().as_secs_f64() },
        }
    }

    /// The end of one call: `transport_error` is the error when the call failed on the
    /// transport, `None` when it got an answer (any answer: a 4xx or a bad body says the
    /// server is up). True when this call opened the breaker: the caller starts the probe.
    pub fn record(&self, transport_error: Option<&str>) -> bool {
        let Ok(mut inner) = self.shared.inner.lock() else { return false };
        let State::Closed { failures } = &mut inner.state else { return false };
        match transport_error {
            None => {
                *failures = 0;
                false
            }
            Some(e) => {
                *failures += 1;
                if self.shared.failures_to_open == 0 || *failures < self.shared.failures_to_open {
                    return false;
                }
                let failures = *failures;
                inner.state = State::Open { since: Instant::now() };
                let t = Transition::Opened { failures, last_error: e.to_owned() };
                tracing::warn!("molmo2 circuit breaker {}", t.describe());
                inner.unreported.push(t);
                true
            }
        }
    }

    /// A probe got an answer: closes the breaker.
    pub fn close(&self) {
        let Ok(mut inner) = self.shared.inner.lock() else { return };
        if let State::Open { since, .. } = inner.state {
            inner.state = State::Closed { failures: 0 };
            let t = Transition::Closed { open_for_s: since.elapsed().as_secs_f64() };
            tracing::info!("molmo2 circuit breaker {}", t.describe());
            inner.unreported.push(t);
        }
    }

    /// Whether calls fail at once now.
    pub fn is_open(&self) -> bool {
        self.shared.inner.lock().map(|i| matches!(i.state, State::Open { .. })).unwrap_or(false)
    }

    /// The transitions since the last call, each reported once.
    pub fn take_transitions(&self) -> Vec<Transition> {
        self.shared.inner.lock().map(|mut i| std::mem::take(&mut i.unreported)).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn opens_after_k_transport_failures_in_a_row_and_closes_on_a_probe() {
        let b = Breaker::new(3, 1.0);
        assert!(!b.record(Some("refused")));
        assert!(!b.record(None), "an answer resets the count");
        assert!(!b.record(Some("refused")));
        assert!(!b.record(Some("refused")));
        assert_eq!(b.admit(), Admit::Go);
        assert!(b.record(Some("timeout")), "the third in a row opens");
        assert!(matches!(b.take_transitions()[..], [Transition::Opened { failures: 3, .. }]));
        assert!(matches!(b.admit(), Admit::FailFast { .. }));
        assert!(!b.record(Some("refused")), "an open breaker does not open again");
        b.close();
        assert!(matches!(b.take_transitions()[..], [Transition::Closed { .. }]));
        assert_eq!(b.admit(), Admit::Go);
        assert!(b.take_transitions().is_empty(), "each transition is reported once");
        let never = Breaker::new(0, 1.0);
        for _ in 0..10 {
            assert!(!never.record(Some("refused")));
        }
        assert_eq!(never.admit(), Admit::Go);
    }
}

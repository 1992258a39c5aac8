//! The world's exclusive controller lease: the first controller that executes while no
//! lease is held takes it, and holds it while one of its liveliness tokens
//! (`<ns>/alive/controller/<id>`, or any key below it) lives; meanwhile every other
//! execute, anonymous ones included, is refused `busy` naming the holder.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use gam_core::keys::KeySpace;
use gam_core::wire::{ErrorCode, ErrorReply};
use zenoh::sample::SampleKind;
use zenoh::Session;

/// How long an execute from a controller the world has not yet seen alive waits for its
/// token (declared just before, it may still be on its way).
const TOKEN_GRACE: Duration = Duration::from_secs(1);

#[derive(Debug, Default)]
struct State {
    /// The live token keys of each controller id.
    alive: BTreeMap<String, BTreeSet<String>>,
    holder: Option<String>,
}

/// The lease of one world, fed by a liveliness subscriber.
#[derive(Debug)]
pub(crate) struct Lease {
    state: Arc<Mutex<State>>,
    keys: KeySpace,
    _tokens: zenoh::pubsub::Subscriber<()>,
}

impl Lease {
    pub(crate) async fn start(session: &Session, keys: &KeySpace) -> Result<Self, zenoh::Error> {
        let state = Arc::new(Mutex::new(State::default()));
        let prefix = format!("{}/", keys.alive("controller"));
        let watch = keys.alive_controllers();
        let s = state.clone();
        let tokens = session
            .liveliness()
            .declare_subscriber(watch)
            .history(true)
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                let Some(id) = key.strip_prefix(&prefix).and_then(|rest| rest.split('/').next()) else { return };
                let mut st = s.lock().unwrap_or_else(PoisonError::into_inner);
                match sample.kind() {
                    SampleKind::Put => {
                        st.alive.entry(id.to_owned()).or_default().insert(key.to_owned());
                    }
                    SampleKind::Delete => {
                        let gone = st.alive.get_mut(id).is_some_and(|keys| {
                            keys.remove(key);
                            keys.is_empty()
                        });
                        if gone {
                            st.alive.remove(id);
                            if st.holder.as_deref() == Some(id) {
                                st.holder = None;
                                tracing::info!(controller = id, "lease released: the controller's liveliness ended");
                            }
                        }
                    }
                }
            })
            .await?;
        Ok(Self { state, keys: keys.clone(), _tokens: tokens })
    }

    /// Whether an execute from `controller` may run now; takes the lease for a named
    /// controller when none is held.
    pub(crate) fn check(&self, controller: Option<&str>) -> Result<(), ErrorReply> {
        let field = Some("controller".to_owned());
        let busy = |holder: &str| {
            ErrorReply::new(
                ErrorCode::Busy,
                format!(
                    "the arm is leased to controller `{holder}` until its liveliness token {} goes away",
                    self.keys.alive_controller(holder)
                ),
                field.clone(),
            )
        };
        let Some(id) = controller else {
            let st = self.state.lock().unwrap_or_else(PoisonError::into_inner);
            return match &st.holder {
                Some(holder) => Err(busy(holder)),
                None => Ok(()),
            };
        };
        let deadline = Instant::now() + TOKEN_GRACE;
        loop {
            {
                let mut st = self.state.lock().unwrap_or_else(PoisonError::into_inner);
                match &st.holder {
                    Some(holder) if holder == id => return Ok(()),
                    Some(holder) => return Err(busy(holder)),
                    None if st.alive.contains_key(id) => {
                        st.holder = Some(id.to_owned());
                        tracing::info!(controller = id, "lease taken");
                        return Ok(());
                    }
                    None => {}
                }
            }
            if Instant::now() >= deadline {
                return Err(ErrorReply::new(
                    ErrorCode::BadRequest,
                    format!(
                        "controller `{id}` has no liveliness token {}: declare it before executing",
                        self.keys.alive_controller(id)
                    ),
                    field,
                ));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

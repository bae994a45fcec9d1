//! The subscriber side of a stream: the newest disparity answers, read in place, with a
//! wake-up per answer.

use super::*;

/// A subscriber of a stream's output: disparity samples (newest wins) and,
/// optionally, every answer header (`answers`).
pub struct StreamSubscriber<S: Service> {
    stream: StreamName,
    disparity: Subscriber<S, [f32], DisparityHeader>,
    answers: Option<Subscriber<S, DisparityHeader, ()>>,
    listener: Listener<S>,
    /// Arrival prediction and spin policy of [`StreamSubscriber::wait_spinning`].
    waiter: Cell<Waiter>,
    _disparity_service: PubSubService<S, [f32], DisparityHeader>,
    _answers_service: Option<PubSubService<S, DisparityHeader, ()>>,
    _event: EventService<S>,
}

impl<S: Service> Debug for StreamSubscriber<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamSubscriber")
            .field("stream", &self.stream)
            .field("answers", &self.answers.is_some())
            .finish_non_exhaustive()
    }
}

/// A received disparity map, read in place from shared memory.
pub type DisparitySample<S> = Sample<S, [f32], DisparityHeader>;

impl<S: Service> StreamSubscriber<S> {
    /// Opens the stream's output services. `with_answers`: also receive every
    /// answer header (ok, error, dropped). `wait_for_daemon`: keep retrying
    /// that long while the stream is not served.
    pub fn connect(
        node: &Node<S>,
        stream: &StreamName,
        with_answers: bool,
        wait_for_daemon: Option<Duration>,
    ) -> Result<Self, IpcError> {
        let disparity_service = wait_until_served(wait_for_daemon, || {
            disparity_service(node, stream, Open::Existing)
        })?;
        let event = wait_until_served(wait_for_daemon, || {
            disparity_event(node, stream, Open::Existing)
        })?;
        let answers_service = if with_answers {
            Some(wait_until_served(wait_for_daemon, || {
                answers_service(node, stream, Open::Existing)
            })?)
        } else {
            None
        };
        let port_error = |port: &'static str, service: String| {
            move |e: &dyn Debug| IpcError::Port {
                port,
                service,
                details: format!("{e:?}"),
            }
        };
        let disparity = disparity_service
            .subscriber_builder()
            .create()
            .map_err(|e| port_error("subscriber", stream.disparity_service())(&e))?;
        let answers = match &answers_service {
            Some(service) => Some(
                service
                    .subscriber_builder()
                    .create()
                    .map_err(|e| port_error("subscriber", stream.answers_service())(&e))?,
            ),
            None => None,
        };
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| port_error("listener", stream.disparity_service())(&e))?;
        Ok(Self {
            stream: stream.clone(),
            disparity,
            answers,
            listener,
            waiter: Cell::new(Waiter::new(SpinPolicy::OFF)),
            _disparity_service: disparity_service,
            _answers_service: answers_service,
            _event: event,
        })
    }

    /// The stream.
    pub fn stream(&self) -> &StreamName {
        &self.stream
    }

    /// Sleeps until the daemon publishes an answer or `timeout` passes;
    /// returns whether it was woken.
    pub fn wait(&self, timeout: Duration) -> Result<bool, IpcError> {
        let mut woken = false;
        self.listener
            .timed_wait(|_| woken = true, timeout)
            .map_err(|e| IpcError::Event {
                service: self.stream.disparity_service(),
                details: format!("{e:?}"),
            })?;
        Ok(woken)
    }

    /// The newest disparity sample, if one arrived.
    pub fn receive_disparity(&self) -> Result<Option<DisparitySample<S>>, IpcError> {
        let sample = self.disparity.receive().map_err(|e| IpcError::Receive {
            service: self.stream.disparity_service(),
            details: format!("{e:?}"),
        })?;
        if let Some(sample) = &sample {
            let now = monotonic_nanos();
            let published = sample.user_header().publish_time_nanos;
            let mut waiter = self.waiter.get();
            waiter.observe(if published > 0 && published <= now {
                published
            } else {
                now
            });
            self.waiter.set(waiter);
        }
        Ok(sample)
    }

    /// Lets [`StreamSubscriber::wait_spinning`] spin up to `policy` around
    /// each predicted publication of a steady stream.
    pub fn set_spin_policy(&mut self, policy: SpinPolicy) {
        let mut waiter = self.waiter.get();
        waiter.set_policy(policy);
        self.waiter.set(waiter);
    }

    /// Counters of the spinning of [`StreamSubscriber::wait_spinning`].
    pub fn spin_stats(&self) -> SpinStats {
        self.waiter.get().stats()
    }

    /// The next answer header, if one arrived (requires `with_answers`).
    pub fn receive_answer(&self) -> Result<Option<DisparityHeader>, IpcError> {
        let Some(answers) = &self.answers else {
            return Ok(None);
        };
        let sample = answers.receive().map_err(|e| IpcError::Receive {
            service: self.stream.answers_service(),
            details: format!("{e:?}"),
        })?;
        Ok(sample.map(|s| *s.payload()))
    }
}

impl<S: Service> StreamSubscriber<S>
where
    Listener<S>: FileDescriptorBased,
{
    /// Like [`StreamSubscriber::wait`], but with the spin policy set by
    /// [`StreamSubscriber::set_spin_policy`]: sleeps on the event until
    /// shortly before the next predicted publication, then spins for a
    /// bounded time on the disparity (and answers) queue ([`crate::wait`]).
    /// With [`SpinPolicy::OFF`] it is a plain sleep on the event.
    pub fn wait_spinning(&self, timeout: Duration) -> Result<bool, IpcError> {
        let mut waiter = self.waiter.get();
        let wake = waiter.wait(
            port_fd(&self.listener),
            timeout,
            true,
            || {
                self.disparity.has_samples().unwrap_or(false)
                    || self
                        .answers
                        .as_ref()
                        .is_some_and(|a| a.has_samples().unwrap_or(false))
            },
            || {
                self.listener.try_wait(|_| {}).ok();
            },
        );
        self.waiter.set(waiter);
        let event_error = |details: String| IpcError::Event {
            service: self.stream.disparity_service(),
            details,
        };
        match wake.map_err(|e| event_error(e.to_string()))? {
            Wake::Event => {
                // Consume the notifications, else the next wait sees them again.
                self.listener
                    .try_wait(|_| {})
                    .map_err(|e| event_error(format!("{e:?}")))?;
                Ok(true)
            }
            Wake::Spun => Ok(true),
            Wake::Timeout => Ok(false),
        }
    }
}

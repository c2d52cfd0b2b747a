//! The decode thread's hand-over to the main thread: a bounded queue that
//! either waits when full (every frame is processed) or, for a real-time
//! source, replaces the frame still waiting with the newer one, so frames
//! that arrive while the previous one is processed are dropped (counted),
//! never queued without bound, and the main thread always gets the newest.

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};

/// What a full queue does with one more item.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WhenFull {
    /// The sender waits.
    Wait,
    /// A waiting item the sender marked replaceable gives way to it.
    ReplaceOldest,
}

struct State<T> {
    queue: VecDeque<(T, bool)>,
    receiver_gone: bool,
    sender_gone: bool,
    replaced: u64,
}

struct Shared<T> {
    state: Mutex<State<T>>,
    changed: Condvar,
    capacity: usize,
    when_full: WhenFull,
}

impl<T> Shared<T> {
    fn lock(&self) -> MutexGuard<'_, State<T>> {
        // A panic on the other side leaves the state consistent: each
        // critical section is a push or a pop.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

pub struct Sender<T>(Arc<Shared<T>>);
pub struct Receiver<T>(Arc<Shared<T>>);

/// A queue of at most `capacity` items (at least 1).
pub fn handoff<T>(capacity: usize, when_full: WhenFull) -> (Sender<T>, Receiver<T>) {
    let shared = Arc::new(Shared {
        state: Mutex::new(State {
            queue: VecDeque::new(),
            receiver_gone: false,
            sender_gone: false,
            replaced: 0,
        }),
        changed: Condvar::new(),
        capacity: capacity.max(1),
        when_full,
    });
    (Sender(shared.clone()), Receiver(shared))
}

impl<T> Sender<T> {
    /// Queue `item`; `replaceable` items may give way to later ones when
    /// the queue is full and replaces (frames do; warnings and the end do
    /// not). Returns the item replaced, if any; `Err` when the receiver has
    /// gone (nobody listens any more).
    pub fn send(&self, item: T, replaceable: bool) -> Result<Option<T>, T> {
        let mut s = self.0.lock();
        loop {
            if s.receiver_gone {
                return Err(item);
            }
            if s.queue.len() < self.0.capacity {
                s.queue.push_back((item, replaceable));
                self.0.changed.notify_all();
                return Ok(None);
            }
            if self.0.when_full == WhenFull::ReplaceOldest && replaceable {
                if let Some(at) = s.queue.iter().position(|(_, r)| *r) {
                    let (old, _) = s.queue.remove(at).expect("position is in range");
                    s.replaced += 1;
                    s.queue.push_back((item, true));
                    self.0.changed.notify_all();
                    return Ok(Some(old));
                }
            }
            s = self.0.changed.wait(s).unwrap_or_else(|e| e.into_inner());
        }
    }
}

impl<T> Drop for Sender<T> {
    fn drop(&mut self) {
        self.0.lock().sender_gone = true;
        self.0.changed.notify_all();
    }
}

impl<T> Receiver<T> {
    /// The next item; `None` once the sender has gone and the queue is empty.
    pub fn recv(&self) -> Option<T> {
        let mut s = self.0.lock();
        loop {
            if let Some((item, _)) = s.queue.pop_front() {
                self.0.changed.notify_all();
                return Some(item);
            }
            if s.sender_gone {
                return None;
            }
            s = self.0.changed.wait(s).unwrap_or_else(|e| e.into_inner());
        }
    }

    /// Items replaced by newer ones so far.
    pub fn replaced(&self) -> u64 {
        self.0.lock().replaced
    }
}

impl<T> Drop for Receiver<T> {
    fn drop(&mut self) {
        self.0.lock().receiver_gone = true;
        self.0.changed.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn waiting_mode_keeps_every_item_in_order() {
        let (tx, rx) = handoff(2, WhenFull::Wait);
        let t = std::thread::spawn(move || {
            for i in 0..100 {
                assert!(tx.send(i, true).unwrap().is_none());
            }
        });
        let got: Vec<i32> = std::iter::from_fn(|| rx.recv()).collect();
        t.join().unwrap();
        assert_eq!(got, (0..100).collect::<Vec<_>>());
        assert_eq!(rx.replaced(), 0);
    }

    #[test]
    fn replacing_mode_drops_the_waiting_frame_not_the_marks() {
        let (tx, rx) = handoff(1, WhenFull::ReplaceOldest);
        assert_eq!(tx.send(1, true), Ok(None));
        assert_eq!(tx.send(2, true), Ok(Some(1)));
        assert_eq!(tx.send(3, true), Ok(Some(2)));
        assert_eq!(rx.recv(), Some(3));
        assert_eq!(rx.replaced(), 2);
        // A mark that is not replaceable waits for room, and is not replaced.
        assert_eq!(tx.send(10, false), Ok(None));
        let t = std::thread::spawn(move || {
            tx.send(11, true).unwrap();
        });
        assert_eq!(rx.recv(), Some(10));
        t.join().unwrap();
        assert_eq!(rx.recv(), Some(11));
        assert_eq!(rx.recv(), None, "the sender has gone");
    }

    #[test]
    fn a_send_after_the_receiver_went_fails() {
        let (tx, rx) = handoff::<u8>(1, WhenFull::Wait);
        tx.send(1, false).unwrap();
        let t = std::thread::spawn(move || tx.send(2, false));
        drop(rx);
        assert_eq!(t.join().unwrap(), Err(2));
    }
}

//! Weights packed once and kept, for products that run again and again on
//! the same weights with nothing recorded (inference, evaluation): the A
//! operand's panels, packed by the first call, are what every later call
//! (and the other threads of the same call) reads instead of packing them
//! again. On an inference of the network that packing is a few percent of
//! the time, twice over where two threads each pack all of A.
//!
//! Soundness rests on `Weak<Storage>`. A convolution registers its weight's
//! storage before its products run (`register`), and keeps the tensor, so
//! the storage is alive and unchanged while they run. Each entry holds a
//! `Weak` to the storage it was made for: the address cannot be reused
//! while the entry lives, and the storage's values cannot change in place
//! behind it either: `Arc::make_mut` (`Tensor::update_data`) moves the
//! values out of an allocation that only weak handles share (the entry is
//! then dead: its `Weak` no longer upgrades), and `Arc::get_mut` refuses
//! one with weak handles. A dead entry is dropped, with its panels, at the
//! next `register` or `sweep`.

use std::any::TypeId;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, Weak};

use crate::dtype::Storage;

/// A weight registered for kept panels: the address of its storage, valid
/// while the caller holds that storage (see the module comment).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) struct WeightId(usize);

/// One packing of one weight: the kernel that reads it and the view of
/// the weight it was packed from (a thread's rows, or all of them).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub(super) struct PackKey {
    pub kernel: TypeId,
    pub off: usize,
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

struct Entry {
    storage: Weak<Storage>,
    packs: HashMap<PackKey, Arc<Vec<f32>>>,
}

impl Entry {
    fn alive(&self) -> bool {
        self.storage.strong_count() > 0
    }
}

/// Most floats kept over all weights (1 GiB); past it, products pack as
/// they would without a registered weight.
const MAX_KEPT: usize = 1 << 28;

/// The registered weights (a network's hundred or so: a list is enough).
struct Kept {
    entries: Vec<(WeightId, Entry)>,
    floats: usize,
}

static KEPT: Mutex<Kept> = Mutex::new(Kept {
    entries: Vec::new(),
    floats: 0,
});

fn kept() -> std::sync::MutexGuard<'static, Kept> {
    // the map stays consistent whatever a panicking holder was doing (each
    // change is one insert or one retain)
    KEPT.lock().unwrap_or_else(|e| e.into_inner())
}

impl Kept {
    fn drop_dead(&mut self) {
        let mut freed = 0;
        self.entries.retain(|(_, e)| {
            let alive = e.alive();
            if !alive {
                freed += e.packs.values().map(|p| p.len()).sum::<usize>();
            }
            alive
        });
        self.floats -= freed;
    }
    fn entry(&mut self, id: WeightId) -> Option<&mut Entry> {
        self.entries
            .iter_mut()
            .find(|(i, _)| *i == id)
            .map(|(_, e)| e)
    }
}

/// Registers `storage` (a weight about to be read by products with nothing
/// recorded) and returns its id; drops the panels of weights gone or
/// changed since.
pub(crate) fn register(storage: &Arc<Storage>) -> WeightId {
    let id = WeightId(Arc::as_ptr(storage) as usize);
    let mut k = kept();
    k.drop_dead();
    // an entry at this address that is still alive is this storage's own
    // (its `Weak` held the address): keep its panels
    if k.entry(id).is_none() {
        let e = Entry {
            storage: Arc::downgrade(storage),
            packs: HashMap::new(),
        };
        k.entries.push((id, e));
    }
    id
}

/// Drops the panels of weights gone or changed (called where products run
/// with a graph recorded: in training, an evaluation's panels go once the
/// optimizer has changed the weights).
pub(crate) fn sweep() {
    let mut k = kept();
    if !k.entries.is_empty() {
        k.drop_dead();
    }
}

/// How many floats are kept now (tests).
pub(crate) fn kept_floats() -> usize {
    kept().floats
}

/// The panels of `key` for weight `id`, packed by `pack` on the first call
/// (outside the lock: two threads may both pack, and the first to finish
/// is kept); `None` when `id` is not registered or the cap is reached.
pub(super) fn panels(
    id: WeightId,
    key: PackKey,
    len: usize,
    pack: impl FnOnce(&mut [f32]),
) -> Option<Arc<Vec<f32>>> {
    {
        let mut k = kept();
        let e = k.entry(id)?;
        if let Some(p) = e.packs.get(&key) {
            return Some(p.clone());
        }
        if k.floats + len > MAX_KEPT {
            return None;
        }
    }
    let mut v = vec![0.0; len];
    pack(&mut v);
    let mut k = kept();
    let e = k.entry(id)?;
    if let Some(p) = e.packs.get(&key) {
        return Some(p.clone());
    }
    let p = Arc::new(v);
    e.packs.insert(key, p.clone());
    k.floats += len;
    Some(p)
}

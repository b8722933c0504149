//! Open things counted per key (connections per address, watch streams per
//! caller), each counted until its slot is dropped.

use std::collections::HashMap;
use std::hash::Hash;
use std::sync::{Arc, Mutex};

/// Counts per key; holds only keys with something open, so its size is
/// bounded by what is open.
pub struct PerKey<K: Hash + Eq>(Arc<Mutex<HashMap<K, usize>>>);

impl<K: Hash + Eq> Default for PerKey<K> {
    fn default() -> Self {
        PerKey(Arc::default())
    }
}

impl<K: Hash + Eq + Clone> PerKey<K> {
    /// Counts one more for `key`, or None when it already holds `cap`.
    pub fn take(&self, key: K, cap: usize) -> Option<Slot<K>> {
        let mut open = self.0.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        let count = open.entry(key.clone()).or_insert(0);
        if *count >= cap {
            return None;
        }
        *count += 1;
        Some(Slot { counts: self.0.clone(), key })
    }
}

/// One counted thing; counted out when dropped.
pub struct Slot<K: Hash + Eq> {
    counts: Arc<Mutex<HashMap<K, usize>>>,
    key: K,
}

impl<K: Hash + Eq> Drop for Slot<K> {
    fn drop(&mut self) {
        let mut open = self.counts.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(count) = open.get_mut(&self.key) {
            *count -= 1;
            if *count == 0 {
                open.remove(&self.key);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_count_per_key_up_to_the_cap_and_back() {
        let open = PerKey::default();
        let a1 = open.take("a", 2).expect("first");
        let _a2 = open.take("a", 2).expect("second");
        assert!(open.take("a", 2).is_none(), "past the cap");
        let b = open.take("b", 2).expect("another key");
        drop(a1);
        assert!(open.take("a", 2).is_some(), "a dropped slot frees its place");
        drop(b);
        assert!(!open.0.lock().unwrap().contains_key("b"), "an empty key is forgotten");
    }
}

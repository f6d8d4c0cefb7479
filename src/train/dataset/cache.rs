//! A small least-recently-used cache of decoded images, bounded by a cost budget.

use std::sync::{Arc, Mutex};

use anyhow::Result;

/// Keeps the most recently used values while their total cost stays within `budget`; the newest value is
/// kept even when it alone is over budget, so the frames being read are never decoded twice in a row.
#[derive(Debug)]
pub(super) struct LruCache<K, V> {
    budget: usize,
    /// Oldest first: (key, value, cost).
    entries: Mutex<Vec<(K, Arc<V>, usize)>>,
}

impl<K: PartialEq + Clone, V> LruCache<K, V> {
    pub fn new(budget: usize) -> Self {
        Self { budget, entries: Mutex::new(Vec::new()) }
    }

    /// The value of `key`, computed by `load` (whose cost is `cost`) on a miss. `load` runs without the lock, so
    /// several threads can load different keys at once.
    pub fn get_or_load(&self, key: &K, load: impl FnOnce() -> Result<V>, cost: impl Fn(&V) -> usize) -> Result<Arc<V>> {
        {
            let mut entries = self.entries.lock().unwrap_or_else(|e| e.into_inner());
            if let Some(pos) = entries.iter().position(|(k, _, _)| k == key) {
                let hit = entries.remove(pos);
                let value = hit.1.clone();
                entries.push(hit);
                return Ok(value);
            }
        }
        let value = Arc::new(load()?);
        let value_cost = cost(&value);
        let mut entries = self.entries.lock().unwrap_or_else(|e| e.into_inner());
        if !entries.iter().any(|(k, _, _)| k == key) {
            entries.push((key.clone(), value.clone(), value_cost));
            let mut total: usize = entries.iter().map(|(_, _, c)| c).sum();
            while total > self.budget && entries.len() > 1 {
                total -= entries.remove(0).2;
            }
        }
        Ok(value)
    }

    #[cfg(test)]
    fn keys(&self) -> Vec<K> {
        self.entries.lock().unwrap().iter().map(|(k, _, _)| k.clone()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evicts_the_least_recently_used_within_the_budget() {
        let cache = LruCache::new(10);
        let load = |v: usize| move || Ok(v);
        let cost = |v: &usize| *v;
        cache.get_or_load(&'a', load(4), cost).unwrap();
        cache.get_or_load(&'b', load(4), cost).unwrap();
        assert_eq!(*cache.get_or_load(&'a', || unreachable!("a is cached"), cost).unwrap(), 4);
        cache.get_or_load(&'c', load(4), cost).unwrap();
        assert_eq!(cache.keys(), ['a', 'c'], "b was the least recently used");
        cache.get_or_load(&'d', load(50), cost).unwrap();
        assert_eq!(cache.keys(), ['d'], "the newest value stays even over budget");
        assert!(cache.get_or_load(&'e', || anyhow::bail!("broken"), cost).is_err());
        assert_eq!(cache.keys(), ['d'], "a failed load caches nothing");
    }
}

//! Round-robin queue over clients: a client that sends many requests cannot starve the others.

use std::collections::VecDeque;

/// Items grouped by client id; `pop` serves clients in turn.
pub struct FairQueue<T> {
    clients: VecDeque<(u128, VecDeque<T>)>,
}

impl<T> Default for FairQueue<T> {
    fn default() -> Self {
        Self {
            clients: VecDeque::new(),
        }
    }
}

impl<T> FairQueue<T> {
    pub fn push(&mut self, client: u128, item: T) {
        match self.clients.iter_mut().find(|(c, _)| *c == client) {
            Some((_, q)) => q.push_back(item),
            None => self.clients.push_back((client, VecDeque::from([item]))),
        }
    }

    /// The oldest item of the client whose turn it is; that client then goes to the back.
    pub fn pop(&mut self) -> Option<T> {
        let (client, mut q) = self.clients.pop_front()?;
        let item = q.pop_front();
        if !q.is_empty() {
            self.clients.push_back((client, q));
        }
        item
    }

    /// Removes the items `keep` rejects, returning how many went.
    pub fn retain(&mut self, mut keep: impl FnMut(&T) -> bool) -> usize {
        let mut removed = 0;
        for (_, q) in &mut self.clients {
            let before = q.len();
            q.retain(&mut keep);
            removed += before - q.len();
        }
        self.clients.retain(|(_, q)| !q.is_empty());
        removed
    }

    #[cfg(test)]
    pub fn len(&self) -> usize {
        self.clients.iter().map(|(_, q)| q.len()).sum()
    }

    #[cfg(test)]
    pub fn is_empty(&self) -> bool {
        self.clients.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serves_clients_in_turn() {
        let mut q = FairQueue::default();
        for i in 0..4 {
            q.push(1, (1, i));
        }
        q.push(2, (2, 0));
        q.push(3, (3, 0));
        q.push(2, (2, 1));
        let order: Vec<_> = std::iter::from_fn(|| q.pop()).collect();
        assert_eq!(
            order,
            vec![(1, 0), (2, 0), (3, 0), (1, 1), (2, 1), (1, 2), (1, 3)]
        );
        assert!(q.is_empty());
    }

    #[test]
    fn retain_drops_items_and_empty_clients() {
        let mut q = FairQueue::default();
        q.push(1, 10);
        q.push(2, 20);
        q.push(2, 21);
        assert_eq!(q.retain(|&x| x != 10 && x != 20), 2);
        assert_eq!(q.len(), 1);
        assert_eq!(q.pop(), Some(21));
        assert_eq!(q.pop(), None);
    }
}

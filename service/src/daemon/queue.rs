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

    /// Pops the head of the next client in turn if `pred` accepts it (to batch it with the
    /// item just popped); otherwise leaves the queue as it was.
    pub fn pop_if(&mut self, pred: impl Fn(&T) -> bool) -> Option<T> {
        let (_, q) = self.clients.front()?;
        if !q.front().is_some_and(&pred) {
            return None;
        }
        self.pop()
    }

    /// Moves the items `keep` rejects into `taken`, in queue order per client.
    pub fn retain_or_take(&mut self, mut keep: impl FnMut(&T) -> bool, taken: &mut Vec<T>) {
        for (_, q) in &mut self.clients {
            let mut kept = VecDeque::with_capacity(q.len());
            for item in q.drain(..) {
                if keep(&item) {
                    kept.push_back(item);
                } else {
                    taken.push(item);
                }
            }
            *q = kept;
        }
        self.clients.retain(|(_, q)| !q.is_empty());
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
    fn pop_if_takes_only_a_matching_head_in_turn() {
        let mut q = FairQueue::default();
        q.push(1, (64, 'a'));
        q.push(2, (64, 'b'));
        q.push(3, (32, 'c'));
        q.push(1, (64, 'd'));
        let first = q.pop().unwrap();
        assert_eq!(first, (64, 'a'));
        assert_eq!(q.pop_if(|x| x.0 == first.0), Some((64, 'b')));
        // Client 3's head does not match: nothing is taken, order is kept.
        assert_eq!(q.pop_if(|x| x.0 == first.0), None);
        assert_eq!(q.pop(), Some((32, 'c')));
        assert_eq!(q.pop(), Some((64, 'd')));
    }

    #[test]
    fn retain_or_take_moves_items_and_drops_empty_clients() {
        let mut q = FairQueue::default();
        q.push(1, 10);
        q.push(2, 20);
        q.push(2, 21);
        let mut taken = Vec::new();
        q.retain_or_take(|&x| x != 10 && x != 20, &mut taken);
        assert_eq!(taken, vec![10, 20]);
        assert_eq!(q.len(), 1);
        assert_eq!(q.pop(), Some(21));
        assert_eq!(q.pop(), None);
    }
}

//! Every job kept, by state and by sequence number: what a page of
//! `GET /v1/jobs` and `/metrics`' job counts read, so that neither walks
//! (nor sorts) the jobs that ended before, which are kept until
//! `--keep-finished-secs` (by default, always).

use std::collections::BTreeSet;

use crate::farm::protocol::JobState;

/// A job's place: its sequence number (unique, the store's index says so),
/// then its id.
type Entry = (u64, String);

/// The jobs by state, each set in sequence order. Kept by the
/// [`super::Scheduler`] wherever a job is added, changes state or goes.
#[derive(Debug, Default)]
pub struct BySeq {
    by_state: [BTreeSet<Entry>; JobState::ALL.len()],
}

fn slot(state: JobState) -> usize {
    // `ALL` lists every state once (a protocol test checks).
    JobState::ALL
        .iter()
        .position(|&s| s == state)
        .unwrap_or_default()
}

impl BySeq {
    pub fn insert(&mut self, seq: u64, id: &str, state: JobState) {
        self.by_state[slot(state)].insert((seq, id.to_owned()));
    }

    pub fn remove(&mut self, seq: u64, id: &str, state: JobState) {
        self.by_state[slot(state)].remove(&(seq, id.to_owned()));
    }

    pub fn moved(&mut self, seq: u64, id: &str, from: JobState, to: JobState) {
        if from != to {
            self.remove(seq, id, from);
            self.insert(seq, id, to);
        }
    }

    /// The jobs in `state`.
    pub fn count(&self, state: JobState) -> u64 {
        self.by_state[slot(state)].len() as u64
    }

    /// The ids of the jobs with a sequence number below `before`, newest
    /// first, of `state` or of every state. Lazy: a page takes what it
    /// shows, whatever the number of jobs kept (every state is a merge of
    /// the five sets, each read from its newest).
    pub fn newest_before(
        &self,
        before: u64,
        state: Option<JobState>,
    ) -> impl Iterator<Item = &str> + '_ {
        let mut heads: Vec<_> = self
            .by_state
            .iter()
            .enumerate()
            .filter(|(i, _)| state.is_none_or(|s| slot(s) == *i))
            .map(|(_, set)| set.range(..(before, String::new())).rev().peekable())
            .collect();
        std::iter::from_fn(move || {
            let newest = heads
                .iter_mut()
                .enumerate()
                .filter_map(|(i, h)| h.peek().map(|e| (i, e.0)))
                .max_by_key(|&(_, seq)| seq)
                .map(|(i, _)| i)?;
            heads[newest].next().map(|(_, id)| id.as_str())
        })
    }

    /// Every entry with its state, for the scheduler's index check.
    #[cfg(test)]
    pub fn entries(&self) -> BTreeSet<(u64, String, &'static str)> {
        JobState::ALL
            .iter()
            .flat_map(|&st| {
                self.by_state[slot(st)]
                    .iter()
                    .map(move |(seq, id)| (*seq, id.clone(), st.name()))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pages_come_newest_first_across_states() {
        let mut b = BySeq::default();
        let states = [
            JobState::Completed,
            JobState::Queued,
            JobState::Failed,
            JobState::Completed,
            JobState::Running,
            JobState::Canceled,
        ];
        for (seq, st) in states.iter().enumerate() {
            b.insert(seq as u64 + 1, &format!("j{}", seq + 1), *st);
        }
        let all: Vec<&str> = b.newest_before(u64::MAX, None).collect();
        assert_eq!(all, ["j6", "j5", "j4", "j3", "j2", "j1"]);
        let before: Vec<&str> = b.newest_before(4, None).collect();
        assert_eq!(before, ["j3", "j2", "j1"]);
        let done: Vec<&str> = b
            .newest_before(u64::MAX, Some(JobState::Completed))
            .collect();
        assert_eq!(done, ["j4", "j1"]);
        b.moved(2, "j2", JobState::Queued, JobState::Running);
        assert_eq!(b.count(JobState::Queued), 0);
        assert_eq!(b.count(JobState::Running), 2);
        let running: Vec<&str> = b.newest_before(u64::MAX, Some(JobState::Running)).collect();
        assert_eq!(running, ["j5", "j2"]);
        b.remove(5, "j5", JobState::Running);
        assert_eq!(
            b.newest_before(6, None).collect::<Vec<_>>(),
            ["j4", "j3", "j2", "j1"]
        );
    }
}

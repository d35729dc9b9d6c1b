//! The ready set of a run: which selected nodes may start, what a node's end releases, what a
//! failure skips. Pure bookkeeping (no registry, no threads, no clock): the coordinator in
//! `run.rs` asks it what is ready and tells it what happened, and the same rules hold whatever
//! runs the nodes.

use std::collections::{BTreeSet, HashMap, VecDeque};

use crate::dag::Dag;

/// The edges a walk follows.
pub(crate) trait Graph {
    fn upstream(&self, i: usize) -> Vec<usize>;
    fn dependents(&self, i: usize) -> Vec<usize>;
    /// Every node, each after its inputs.
    fn order(&self) -> Vec<usize>;
}

impl Graph for Dag {
    fn upstream(&self, i: usize) -> Vec<usize> {
        Dag::upstream(self, i).collect()
    }
    fn dependents(&self, i: usize) -> Vec<usize> {
        Dag::dependents(self, i).collect()
    }
    fn order(&self) -> Vec<usize> {
        self.order.clone()
    }
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(crate) enum Progress {
    /// An input is not done yet.
    Waiting,
    /// Every input is done; it may start.
    Ready,
    Running,
    /// Another runner holds its key; looked at again later.
    HeldElsewhere,
    Done,
    Failed,
    /// An input failed.
    Skipped,
}

pub(crate) struct Walker {
    selected: BTreeSet<usize>,
    state: HashMap<usize, Progress>,
    /// Per node, its selected inputs not yet done.
    unfinished_inputs: HashMap<usize, usize>,
    ready: VecDeque<usize>,
    held: Vec<usize>,
}

impl Walker {
    /// The selected nodes, those without a selected input ready in the graph's order.
    pub(crate) fn new(graph: &impl Graph, selected: &BTreeSet<usize>) -> Walker {
        let mut unfinished_inputs = HashMap::new();
        for &i in selected {
            let inputs: BTreeSet<usize> = graph
                .upstream(i)
                .into_iter()
                .filter(|u| selected.contains(u))
                .collect();
            unfinished_inputs.insert(i, inputs.len());
        }
        let mut state: HashMap<usize, Progress> =
            selected.iter().map(|&i| (i, Progress::Waiting)).collect();
        let ready: VecDeque<usize> = graph
            .order()
            .into_iter()
            .filter(|i| selected.contains(i) && unfinished_inputs[i] == 0)
            .collect();
        for i in &ready {
            state.insert(*i, Progress::Ready);
        }
        Walker {
            selected: selected.clone(),
            state,
            unfinished_inputs,
            ready,
            held: Vec::new(),
        }
    }

    /// The next node that may start, in the order nodes became ready.
    pub(crate) fn next_ready(&mut self) -> Option<usize> {
        self.ready.pop_front()
    }

    pub(crate) fn has_ready(&self) -> bool {
        !self.ready.is_empty()
    }

    pub(crate) fn started(&mut self, i: usize) {
        self.state.insert(i, Progress::Running);
    }

    /// Another runner holds the node's key: it waits for [`Walker::retry_held`].
    pub(crate) fn held_elsewhere(&mut self, i: usize) {
        self.state.insert(i, Progress::HeldElsewhere);
        self.held.push(i);
    }

    pub(crate) fn has_held(&self) -> bool {
        !self.held.is_empty()
    }

    /// The nodes held elsewhere are ready again, to be looked at once more.
    pub(crate) fn retry_held(&mut self) {
        for i in self.held.drain(..) {
            self.state.insert(i, Progress::Ready);
            self.ready.push_back(i);
        }
    }

    /// The node is done (run, cached or done by another runner): each dependent whose inputs
    /// are now all done becomes ready.
    pub(crate) fn done(&mut self, graph: &impl Graph, i: usize) {
        self.state.insert(i, Progress::Done);
        let dependents: BTreeSet<usize> = graph
            .dependents(i)
            .into_iter()
            .filter(|d| self.selected.contains(d))
            .collect();
        for d in dependents {
            let n = self
                .unfinished_inputs
                .get_mut(&d)
                .expect("selected nodes are counted");
            *n -= 1;
            if *n == 0 && self.state[&d] == Progress::Waiting {
                self.state.insert(d, Progress::Ready);
                self.ready.push_back(d);
            }
        }
    }

    /// The node failed or was cancelled; its dependents stay waiting (see
    /// [`Walker::skip_dependents`]).
    pub(crate) fn failed(&mut self, i: usize) {
        self.state.insert(i, Progress::Failed);
    }

    /// Everything downstream of a failed node that still waits is skipped; returns those nodes.
    pub(crate) fn skip_dependents(&mut self, graph: &impl Graph, failed: usize) -> Vec<usize> {
        let mut skipped = Vec::new();
        let mut stack = graph.dependents(failed);
        while let Some(d) = stack.pop() {
            if self.selected.contains(&d) && self.state[&d] == Progress::Waiting {
                self.state.insert(d, Progress::Skipped);
                skipped.push(d);
                stack.extend(graph.dependents(d));
            }
        }
        skipped
    }

    /// The nodes that never started (waiting, ready or held elsewhere), in index order: what a
    /// stopped or cancelled run leaves.
    pub(crate) fn not_started(&self) -> Vec<usize> {
        let mut left: Vec<usize> = self
            .state
            .iter()
            .filter(|(_, p)| {
                matches!(
                    p,
                    Progress::Waiting | Progress::Ready | Progress::HeldElsewhere
                )
            })
            .map(|(&i, _)| i)
            .collect();
        left.sort_unstable();
        left
    }

    #[cfg(test)]
    fn progress(&self, i: usize) -> Progress {
        self.state[&i]
    }
}

/// The selected nodes in waves, for an executor that submits a wave at a time (Slurm): each
/// node one wave after the latest of its selected inputs (its depth among them), a wave's nodes
/// in index order. The same walk as a local run's, every node of a wave done at once.
pub(crate) fn waves(graph: &impl Graph, selected: &BTreeSet<usize>) -> Vec<Vec<usize>> {
    let mut walk = Walker::new(graph, selected);
    let mut waves = Vec::new();
    loop {
        let mut wave: Vec<usize> = std::iter::from_fn(|| walk.next_ready()).collect();
        if wave.is_empty() {
            return waves;
        }
        for &i in &wave {
            walk.done(graph, i);
        }
        wave.sort_unstable();
        waves.push(wave);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A graph by its edges (upstream, downstream), nodes 0..n in index order.
    struct Edges(usize, Vec<(usize, usize)>);

    impl Graph for Edges {
        fn upstream(&self, i: usize) -> Vec<usize> {
            self.1.iter().filter(|e| e.1 == i).map(|e| e.0).collect()
        }
        fn dependents(&self, i: usize) -> Vec<usize> {
            self.1.iter().filter(|e| e.0 == i).map(|e| e.1).collect()
        }
        fn order(&self) -> Vec<usize> {
            (0..self.0).collect()
        }
    }

    fn all(n: usize) -> BTreeSet<usize> {
        (0..n).collect()
    }

    /// 0 -> 1, 0 -> 2, 1 -> 3, 2 -> 3, 3 -> 4: a diamond and a tail.
    fn diamond() -> Edges {
        Edges(5, vec![(0, 1), (0, 2), (1, 3), (2, 3), (3, 4)])
    }

    fn drain(w: &mut Walker) -> Vec<usize> {
        std::iter::from_fn(|| w.next_ready()).collect()
    }

    #[test]
    fn a_node_is_ready_once_every_input_is_done() {
        let g = diamond();
        let mut w = Walker::new(&g, &all(5));
        assert_eq!(drain(&mut w), [0]);
        w.started(0);
        w.done(&g, 0);
        assert_eq!(drain(&mut w), [1, 2]);
        w.done(&g, 1);
        assert!(!w.has_ready(), "3 still waits on 2");
        assert_eq!(w.progress(3), Progress::Waiting);
        w.done(&g, 2);
        assert_eq!(drain(&mut w), [3]);
        w.done(&g, 3);
        assert_eq!(drain(&mut w), [4]);
        w.done(&g, 4);
        assert!(w.not_started().is_empty());
    }

    #[test]
    fn a_failure_skips_everything_downstream_and_nothing_else() {
        // 0 -> 1 -> 2, and 3 on its own.
        let g = Edges(4, vec![(0, 1), (1, 2)]);
        let mut w = Walker::new(&g, &all(4));
        assert_eq!(drain(&mut w), [0, 3]);
        w.failed(0);
        let mut skipped = w.skip_dependents(&g, 0);
        skipped.sort_unstable();
        assert_eq!(skipped, [1, 2]);
        w.done(&g, 3);
        assert!(!w.has_ready());
        assert!(w.not_started().is_empty());
        assert_eq!(w.progress(2), Progress::Skipped);
    }

    #[test]
    fn a_stopped_walk_leaves_what_never_started() {
        let g = diamond();
        let mut w = Walker::new(&g, &all(5));
        assert_eq!(drain(&mut w), [0]);
        w.done(&g, 0);
        let _ = w.next_ready();
        w.failed(1);
        // Without skipping (the run stops): 2 is ready, 3 and 4 wait; none started.
        assert_eq!(w.not_started(), [2, 3, 4]);
    }

    #[test]
    fn a_node_held_elsewhere_comes_back_when_retried() {
        let g = diamond();
        let mut w = Walker::new(&g, &all(5));
        let first = w.next_ready().unwrap();
        w.held_elsewhere(first);
        assert!(w.has_held() && !w.has_ready());
        assert_eq!(w.not_started(), [0, 1, 2, 3, 4]);
        w.retry_held();
        assert!(!w.has_held());
        assert_eq!(drain(&mut w), [0]);
    }

    #[test]
    fn waves_follow_the_longest_path_to_each_node() {
        // 0 -> 1 -> 3 and 0 -> 3 directly: 3 waits for 1, so it is in the third wave; 2 alone.
        let g = Edges(4, vec![(0, 1), (1, 3), (0, 3)]);
        assert_eq!(waves(&g, &all(4)), [vec![0, 2], vec![1], vec![3]]);
        assert_eq!(
            waves(&diamond(), &all(5)),
            [vec![0], vec![1, 2], vec![3], vec![4]]
        );
        // Without 1 selected, 3 follows 0 at once.
        let selected: BTreeSet<usize> = [0, 3].into_iter().collect();
        assert_eq!(waves(&g, &selected), [vec![0], vec![3]]);
    }

    #[test]
    fn only_selected_nodes_count() {
        // Selecting 2 and 3 of 0 -> 1 -> 2 -> 3: 2's input is not selected, so it starts ready.
        let g = Edges(4, vec![(0, 1), (1, 2), (2, 3)]);
        let selected: BTreeSet<usize> = [2, 3].into_iter().collect();
        let mut w = Walker::new(&g, &selected);
        assert_eq!(drain(&mut w), [2]);
        w.done(&g, 2);
        assert_eq!(drain(&mut w), [3]);
    }
}

//! Sweep expansion: stage declarations become stage instances (nodes) in a petgraph DAG.
//!
//! A node's coordinates are its stage's own sweep axes plus every axis it inherits from its
//! inputs; an input binds the upstream nodes that agree on the shared coordinates (a natural
//! join), and `gather` lets one node read all upstream nodes along the gathered axes.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt::Write;

use petgraph::graph::{DiGraph, NodeIndex};
use petgraph::visit::EdgeRef;
use petgraph::Direction;
use xslider_store::hash_bytes;

use crate::config::{stage_order, Experiment, Gather, InputBinding, Source, StageDecl, SEED_AXIS};
use crate::params::{ParamValue, Params};

#[derive(Clone, Debug, PartialEq, Eq)]
pub enum InputRef {
    Node(usize),
    /// A data source's instance (a fixed source has one, index 0).
    Data {
        source: String,
        instance: usize,
    },
}

#[derive(Clone, Debug)]
pub struct NodeSpec {
    /// `stage` or `stage[axis=value,...]`, axes sorted: stable, readable, usable as a target.
    pub id: String,
    pub stage: String,
    pub kind: String,
    pub axes: BTreeMap<String, ParamValue>,
    pub seed: u64,
    pub params: Params,
    /// The seed group: same stage and coordinates except the seed.
    pub group_id: String,
    pub inputs: BTreeMap<String, Vec<InputRef>>,
    /// Per input slot whose bound inputs have coordinates the stage reads
    /// ([`crate::Stage::reads_axes`]): each one's, in binding order. What the stage sees as
    /// their axes, and so part of the key.
    pub coordinates: BTreeMap<String, Vec<BTreeMap<String, ParamValue>>>,
}

/// An input slot, the upstream axes it shares, and what it may bind (upstream nodes or data
/// source instances) by their projection onto those axes.
type SlotLookup<'a> = (&'a str, BTreeSet<String>, HashMap<String, Vec<InputRef>>);

pub struct Dag {
    pub nodes: Vec<NodeSpec>,
    pub graph: DiGraph<usize, String>,
    /// Node indices with every node after its inputs.
    pub order: Vec<usize>,
    by_id: HashMap<String, usize>,
}

pub fn node_id(stage: &str, axes: &BTreeMap<String, ParamValue>) -> String {
    if axes.is_empty() {
        return stage.to_owned();
    }
    let coordinates: Vec<String> = axes.iter().map(|(k, v)| format!("{k}={v}")).collect();
    format!("{stage}[{}]", coordinates.join(","))
}

/// `data.NAME`, or `data.NAME[axis=value,...]` for an instance of a swept source.
pub fn data_id(experiment: &Experiment, source: &str, instance: usize) -> String {
    node_id(
        &format!("data.{source}"),
        &experiment.data[source].instances[instance].axes,
    )
}

fn axes_key(axes: &BTreeMap<String, ParamValue>, keep: &BTreeSet<String>) -> String {
    let projected: BTreeMap<&String, &ParamValue> =
        axes.iter().filter(|(k, _)| keep.contains(*k)).collect();
    serde_json::to_string(&projected).expect("axes serialise")
}

fn cartesian(sweep: &[(String, Vec<ParamValue>)]) -> Vec<BTreeMap<String, ParamValue>> {
    let mut combos = vec![BTreeMap::new()];
    for (axis, values) in sweep {
        let mut next = Vec::with_capacity(combos.len() * values.len());
        for combo in &combos {
            for value in values {
                let mut c = combo.clone();
                c.insert(axis.clone(), value.clone());
                next.push(c);
            }
        }
        combos = next;
    }
    combos
}

impl Dag {
    pub fn expand(experiment: &Experiment) -> Dag {
        let mut expansion = Expansion {
            experiment,
            nodes: Vec::new(),
            of_stage: HashMap::new(),
        };
        for stage_name in stage_order(&experiment.stages) {
            expansion.expand_stage(stage_name);
        }
        let nodes = expansion.nodes;
        let graph = input_graph(&nodes);
        let by_id = nodes
            .iter()
            .enumerate()
            .map(|(i, n)| (n.id.clone(), i))
            .collect();
        // Expansion walks stages in dependency order, so node order is already topological.
        let order = (0..nodes.len()).collect();
        Dag {
            nodes,
            graph,
            order,
            by_id,
        }
    }

    pub fn index_of(&self, node_id: &str) -> Option<usize> {
        self.by_id.get(node_id).copied()
    }

    pub fn dependents(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        self.graph
            .neighbors_directed(NodeIndex::new(i), Direction::Outgoing)
            .map(|n| n.index())
    }

    pub fn upstream(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        self.graph
            .neighbors_directed(NodeIndex::new(i), Direction::Incoming)
            .map(|n| n.index())
    }

    /// The nodes that the targets need: each target (a node id, a stage name or a stage kind)
    /// with everything upstream of it. No targets select everything.
    pub fn select(&self, targets: &[String]) -> Result<BTreeSet<usize>, String> {
        if targets.is_empty() {
            return Ok((0..self.nodes.len()).collect());
        }
        let mut stack = Vec::new();
        for target in targets {
            let matched: Vec<usize> = match self.index_of(target) {
                Some(i) => vec![i],
                None => (0..self.nodes.len())
                    .filter(|&i| self.nodes[i].stage == *target || self.nodes[i].kind == *target)
                    .collect(),
            };
            if matched.is_empty() {
                return Err(format!("target `{target}` is neither a node id, a stage name nor a stage kind of this experiment"));
            }
            stack.extend(matched);
        }
        let mut selected = BTreeSet::new();
        while let Some(i) = stack.pop() {
            if selected.insert(i) {
                stack.extend(self.upstream(i));
            }
        }
        Ok(selected)
    }

    pub fn to_dot(&self, experiment: &Experiment) -> String {
        let mut out = String::from(
            "digraph xslider {\n  rankdir=LR;\n  node [shape=box, fontname=\"monospace\"];\n",
        );
        for (name, source) in &experiment.data {
            for i in 0..source.instances.len() {
                let id = data_id(experiment, name, i);
                let _ = writeln!(out, "  \"{id}\" [shape=cylinder];");
            }
        }
        for node in &self.nodes {
            let _ = writeln!(
                out,
                "  \"{}\" [label=\"{}\\n({})\"];",
                node.id, node.id, node.kind
            );
        }
        for node in &self.nodes {
            for (slot, refs) in &node.inputs {
                for r in refs {
                    let from = match r {
                        InputRef::Node(i) => self.nodes[*i].id.clone(),
                        InputRef::Data { source, instance } => {
                            data_id(experiment, source, *instance)
                        }
                    };
                    let _ = writeln!(out, "  \"{from}\" -> \"{}\" [label=\"{slot}\"];", node.id);
                }
            }
        }
        out.push_str("}\n");
        out
    }

    pub fn to_mermaid(&self, experiment: &Experiment) -> String {
        // Mermaid ids cannot hold brackets or `=`: number the nodes and put ids in labels.
        let mut out = String::from("flowchart LR\n");
        let mut data_index: HashMap<(&str, usize), usize> = HashMap::new();
        for (name, source) in &experiment.data {
            for i in 0..source.instances.len() {
                let d = data_index.len();
                data_index.insert((name.as_str(), i), d);
                let id = data_id(experiment, name, i);
                let _ = writeln!(out, "  d{d}[(\"{id}\")]");
            }
        }
        for (i, node) in self.nodes.iter().enumerate() {
            let _ = writeln!(out, "  n{i}[\"{}<br/>({})\"]", node.id, node.kind);
        }
        for (i, node) in self.nodes.iter().enumerate() {
            for (slot, refs) in &node.inputs {
                for r in refs {
                    let from = match r {
                        InputRef::Node(j) => format!("n{j}"),
                        InputRef::Data { source, instance } => {
                            format!("d{}", data_index[&(source.as_str(), *instance)])
                        }
                    };
                    let _ = writeln!(out, "  {from} -->|{slot}| n{i}");
                }
            }
        }
        out
    }

    pub fn edges(&self) -> Vec<(usize, usize, &str)> {
        self.graph
            .edge_references()
            .map(|e| (e.source().index(), e.target().index(), e.weight().as_str()))
            .collect()
    }
}

fn natural_join(
    left: Vec<BTreeMap<String, ParamValue>>,
    right: &[BTreeMap<String, ParamValue>],
) -> Vec<BTreeMap<String, ParamValue>> {
    let mut joined = Vec::with_capacity(left.len() * right.len().max(1));
    for l in &left {
        for r in right {
            if r.iter().all(|(k, v)| l.get(k).is_none_or(|lv| lv == v)) {
                let mut merged = l.clone();
                merged.extend(r.iter().map(|(k, v)| (k.clone(), v.clone())));
                joined.push(merged);
            }
        }
    }
    joined
}

/// The nodes of the stages expanded so far: what a later stage's inputs bind.
struct Expansion<'e> {
    experiment: &'e Experiment,
    nodes: Vec<NodeSpec>,
    of_stage: HashMap<&'e str, Vec<usize>>,
}

impl<'e> Expansion<'e> {
    fn expand_stage(&mut self, stage_name: &'e str) {
        let experiment = self.experiment;
        let decl = &experiment.stages[stage_name];
        let mut assignments = cartesian(&decl.sweep);
        let mut slot_lookup: Vec<SlotLookup<'_>> = Vec::new();
        for (slot, binding) in &decl.inputs {
            let Some(candidates) = self.candidates(binding) else {
                continue;
            };
            let (lookup, projections) = index_by_projection(slot, binding, candidates);
            assignments = natural_join(assignments, &projections);
            slot_lookup.push(lookup);
        }
        let mut indices = Vec::with_capacity(assignments.len());
        for axes in assignments {
            let node = self.node(stage_name, decl, &slot_lookup, axes);
            indices.push(self.nodes.len());
            self.nodes.push(node);
        }
        self.of_stage.insert(stage_name, indices);
    }

    /// What an input slot may bind, each with its coordinates upstream. A slot that sweeps
    /// data sources has none: its axis is the stage's own.
    fn candidates(
        &self,
        binding: &InputBinding,
    ) -> Option<Vec<(InputRef, &BTreeMap<String, ParamValue>)>> {
        let candidates = match &binding.source {
            Source::Stage(upstream) => self.of_stage[upstream.as_str()]
                .iter()
                .map(|&i| (InputRef::Node(i), &self.nodes[i].axes))
                .collect(),
            Source::Data(name) => self.experiment.data[name]
                .instances
                .iter()
                .enumerate()
                .map(|(i, instance)| {
                    let r = InputRef::Data {
                        source: name.clone(),
                        instance: i,
                    };
                    (r, &instance.axes)
                })
                .collect(),
            Source::DataSweep(_) => return None,
        };
        Some(candidates)
    }

    fn node(
        &self,
        stage_name: &str,
        decl: &StageDecl,
        slot_lookup: &[SlotLookup<'_>],
        axes: BTreeMap<String, ParamValue>,
    ) -> NodeSpec {
        let params = node_params(decl, &axes);
        let inputs = bind_inputs(decl, slot_lookup, &axes);
        let seed = match axes.get(SEED_AXIS) {
            Some(ParamValue::Int(s)) => *s as u64,
            _ => 0,
        };
        let group_id = group_id(&self.experiment.name, stage_name, &axes);
        let coordinates = self.coordinates(decl.stage.reads_axes(), &inputs);
        NodeSpec {
            id: node_id(stage_name, &axes),
            stage: stage_name.to_owned(),
            kind: decl.kind.clone(),
            axes,
            seed,
            params: Params(params),
            group_id,
            inputs,
            coordinates,
        }
    }

    /// Only the axes the stage reads: the others must not reach it, nor its key.
    fn coordinates(
        &self,
        read: &[&str],
        inputs: &BTreeMap<String, Vec<InputRef>>,
    ) -> BTreeMap<String, Vec<BTreeMap<String, ParamValue>>> {
        inputs
            .iter()
            .map(|(slot, refs)| {
                let axes: Vec<BTreeMap<String, ParamValue>> = refs
                    .iter()
                    .map(|r| {
                        self.axes_of(r)
                            .iter()
                            .filter(|(axis, _)| read.contains(&axis.as_str()))
                            .map(|(axis, value)| (axis.clone(), value.clone()))
                            .collect()
                    })
                    .collect();
                (slot.clone(), axes)
            })
            .filter(|(_, axes)| axes.iter().any(|a| !a.is_empty()))
            .collect()
    }

    fn axes_of(&self, r: &InputRef) -> &BTreeMap<String, ParamValue> {
        match r {
            InputRef::Node(i) => &self.nodes[*i].axes,
            InputRef::Data { source, instance } => {
                &self.experiment.data[source].instance(*instance).axes
            }
        }
    }
}

/// A slot's lookup, and the distinct projections of its candidates onto the shared axes in
/// the order first seen: what the stage's assignments are joined with.
fn index_by_projection<'a>(
    slot: &'a str,
    binding: &InputBinding,
    candidates: Vec<(InputRef, &BTreeMap<String, ParamValue>)>,
) -> (SlotLookup<'a>, Vec<BTreeMap<String, ParamValue>>) {
    let upstream_axes: BTreeSet<String> = candidates
        .first()
        .map(|(_, axes)| local_axes(binding, axes).into_keys().collect())
        .unwrap_or_default();
    let shared: BTreeSet<String> = match &binding.gather {
        Gather::Nothing => upstream_axes,
        Gather::All => BTreeSet::new(),
        Gather::Axes(gathered) => upstream_axes
            .into_iter()
            .filter(|a| !gathered.contains(a))
            .collect(),
    };
    let mut by_projection: HashMap<String, Vec<InputRef>> = HashMap::new();
    let mut projections: Vec<BTreeMap<String, ParamValue>> = Vec::new();
    for (r, axes) in candidates {
        let axes_here = local_axes(binding, axes);
        let key = axes_key(&axes_here, &shared);
        let entry = by_projection.entry(key).or_default();
        if entry.is_empty() {
            projections.push(
                axes_here
                    .iter()
                    .filter(|(k, _)| shared.contains(*k))
                    .map(|(k, v)| (k.clone(), v.clone()))
                    .collect(),
            );
        }
        entry.push(r);
    }
    ((slot, shared, by_projection), projections)
}

/// Upstream axes under their names here: gathered ones keep theirs (they do not reach this
/// stage), the others go through the binding's `rename`.
fn local_axes(
    binding: &InputBinding,
    axes: &BTreeMap<String, ParamValue>,
) -> BTreeMap<String, ParamValue> {
    axes.iter()
        .map(|(k, v)| {
            let gathered = matches!(&binding.gather, Gather::Axes(g) if g.contains(k));
            (
                if gathered {
                    k.clone()
                } else {
                    binding.local_axis(k)
                },
                v.clone(),
            )
        })
        .collect()
}

fn node_params(
    decl: &StageDecl,
    axes: &BTreeMap<String, ParamValue>,
) -> BTreeMap<String, ParamValue> {
    let mut params = decl.params.clone();
    for (axis, _) in &decl.sweep {
        if axis != SEED_AXIS && !decl.input_axes.contains(axis) {
            params.insert(axis.clone(), axes[axis].clone());
        }
    }
    for (param, per) in &decl.per_axis {
        let value = per
            .at(&axes[&per.axis])
            .expect("validated: every value of the axis has one");
        params.insert(param.clone(), value.clone());
    }
    params
}

fn bind_inputs(
    decl: &StageDecl,
    slot_lookup: &[SlotLookup<'_>],
    axes: &BTreeMap<String, ParamValue>,
) -> BTreeMap<String, Vec<InputRef>> {
    let mut inputs: BTreeMap<String, Vec<InputRef>> = BTreeMap::new();
    for (slot, binding) in &decl.inputs {
        if let Source::DataSweep(_) = &binding.source {
            let ParamValue::Str(name) = &axes[slot] else {
                unreachable!("data sweep axes hold source names")
            };
            let r = InputRef::Data {
                source: name.clone(),
                instance: 0,
            };
            inputs.insert(slot.clone(), vec![r]);
        }
    }
    for (slot, shared, by_projection) in slot_lookup {
        let bound = by_projection
            .get(&axes_key(axes, shared))
            .cloned()
            .unwrap_or_default();
        inputs.insert(slot.to_string(), bound);
    }
    inputs
}

/// The seed group's id: the node's coordinates without the seed.
fn group_id(experiment: &str, stage_name: &str, axes: &BTreeMap<String, ParamValue>) -> String {
    let mut group_axes = axes.clone();
    group_axes.remove(SEED_AXIS);
    hash_bytes(
        format!(
            "{}\0{}\0{}",
            experiment,
            stage_name,
            serde_json::to_string(&group_axes).expect("axes serialise")
        )
        .as_bytes(),
    )
    .short()
    .to_owned()
}

fn input_graph(nodes: &[NodeSpec]) -> DiGraph<usize, String> {
    let mut graph = DiGraph::with_capacity(nodes.len(), nodes.len());
    for i in 0..nodes.len() {
        graph.add_node(i);
    }
    for (i, node) in nodes.iter().enumerate() {
        for (slot, refs) in &node.inputs {
            for r in refs {
                if let InputRef::Node(upstream) = r {
                    graph.add_edge(NodeIndex::new(*upstream), NodeIndex::new(i), slot.clone());
                }
            }
        }
    }
    graph
}

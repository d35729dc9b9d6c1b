//! The training loop as a stage runs it: pooled inputs, adaptation to unlabelled domains,
//! checkpoints, the epoch history and the model file.

use super::*;

/// Reports epochs to the registry, progress to the engine, and observes cancellation.
pub(super) struct StageHooks<'c, 'a> {
    ctx: &'c mut StageContext<'a>,
    epochs: usize,
    /// When the epoch now running began.
    epoch_started: std::time::Instant,
    /// Wall time of each epoch this execution ran, by epoch.
    epoch_seconds: Vec<(usize, f64)>,
    /// An adapted training, whose objective's share of the loss is a series too.
    adapted: bool,
}

impl<M: ?Sized> TrainHooks<M> for StageHooks<'_, '_> {
    fn batch(&mut self, epoch: usize, done: usize, total: usize) -> Result<(), ModelError> {
        if self.ctx.is_cancelled() {
            return Err(ModelError::Cancelled);
        }
        self.ctx
            .progress((epoch * total + done) as u64, (self.epochs * total) as u64);
        Ok(())
    }
    fn epoch(&mut self, r: &EpochRecord) -> Result<(), ModelError> {
        let step = r.epoch as i64;
        self.ctx.series("train_loss", step, r.train_loss);
        self.ctx.series("validation_loss", step, r.validation_loss);
        self.ctx.series("learning_rate", step, r.learning_rate);
        self.ctx.series("grad_norm", step, r.grad_norm_mean);
        if self.adapted {
            self.ctx.series("adaptation_loss", step, r.adaptation_loss);
        }
        // One readable line per epoch in the node's log.
        tracing::info!(
            "epoch {}/{}: train_loss {:.5} validation_loss {:.5} learning_rate {:.2e} grad_norm {:.3} clipped_batches {} ({:.1} s)",
            r.epoch + 1,
            self.epochs,
            r.train_loss,
            r.validation_loss,
            r.learning_rate,
            r.grad_norm_mean,
            r.clipped_batches,
            self.epoch_started.elapsed().as_secs_f64()
        );
        self.epoch_seconds
            .push((r.epoch, self.epoch_started.elapsed().as_secs_f64()));
        self.epoch_started = std::time::Instant::now();
        Ok(())
    }
}

pub(super) fn history_table(history: &[EpochRecord]) -> Result<RecordBatch, StagesError> {
    let f = |g: &dyn Fn(&EpochRecord) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from(
            history.iter().map(g).collect::<Vec<_>>(),
        ))
    };
    Ok(RecordBatch::try_new(
        Arc::new(Schema::new(vec![
            Field::new("epoch", DataType::Int32, false),
            Field::new("train_loss", DataType::Float64, false),
            Field::new("validation_loss", DataType::Float64, false),
            Field::new("learning_rate", DataType::Float64, false),
            Field::new("grad_norm_mean", DataType::Float64, false),
            Field::new("clipped_batches", DataType::Int32, false),
        ])),
        vec![
            Arc::new(Int32Array::from(
                history.iter().map(|r| r.epoch as i32).collect::<Vec<_>>(),
            )),
            f(&|r| r.train_loss),
            f(&|r| r.validation_loss),
            f(&|r| r.learning_rate),
            f(&|r| r.grad_norm_mean),
            Arc::new(Int32Array::from(
                history
                    .iter()
                    .map(|r| r.clipped_batches as i32)
                    .collect::<Vec<_>>(),
            )),
        ],
    )?)
}

/// How an adapted training uses the gathered domains: which are labelled sources, and the
/// method that uses the rest.
#[derive(Clone, Debug, Serialize)]
pub(super) struct AdaptationPlan {
    pub(super) method: AdaptationMethod,
    /// The labelled domains (values of the inputs' `domain` axis).
    pub(super) sources: Vec<f64>,
    pub(super) ot: xslider_models::adapt::JointOtConfig,
    pub(super) discriminator: DomainDiscriminatorConfig,
    /// Target sequences per step as a share of the source batch.
    pub(super) target_batch_share: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub(super) enum AdaptationMethod {
    /// The tracker on the pooled labelled domains alone.
    Augment,
    /// The paper's optimal-transport adaptation to the unlabelled domains.
    Ot,
    /// Continuously indexed domain adaptation: a discriminator regresses the domain index.
    Cida,
    /// Its probabilistic variant: the discriminator predicts the index's mean and variance.
    Pcida,
}

impl AdaptationMethod {
    /// Whether the method trains on the unlabelled domains' inputs.
    pub(super) fn uses_targets(self) -> bool {
        self != AdaptationMethod::Augment
    }
    /// Whether the encoder takes the domain index.
    pub(super) fn indexed(self) -> bool {
        matches!(self, AdaptationMethod::Cida | AdaptationMethod::Pcida)
    }
}

/// The shared body of the two training stages.
pub(super) fn run_training(
    ctx: &mut StageContext<'_>,
    architecture: Architecture,
    target: Target,
    frame: InputFrame,
    channels: Vec<String>,
    window: usize,
) -> Result<(), StageError> {
    run_training_with(ctx, architecture, target, frame, channels, window, None)
}

/// The pooled training splits of some segmentation inputs.
pub(super) struct Pooled {
    /// Raw inputs [n, T, C].
    raw: Vec<f64>,
    targets: Vec<f32>,
    /// Samples per sequence (0 where no input holds a sequence).
    samples: usize,
    /// Each sequence's input, by its position in the inputs.
    input_of: Vec<usize>,
}

pub(super) fn pooled_splits(
    inputs: &[&InputArtifacts],
    frame: InputFrame,
    channels: &[String],
    target: Target,
    window: usize,
) -> Result<Pooled, StageError> {
    let channel_refs = split_columns(frame, channels);
    let (mut raw, mut raw_targets, mut samples) = (Vec::new(), Vec::new(), 0);
    let mut input_of = Vec::new();
    for (position, input) in inputs.iter().enumerate() {
        let split = SplitTable::read(input.path("train")?, &channel_refs)?;
        if split.ids.is_empty() {
            continue;
        }
        check_fused_heading(&split, frame)?;
        if samples != 0 && split.length != samples {
            return Err(StageError::bad_input(format!(
                "the pooled segmentations have sequences of {samples} and {} samples",
                split.length
            )));
        }
        samples = split.length;
        if samples % window != 0 {
            return Err(StageError::bad_input(format!(
                "sequences of {samples} samples are not a whole number of {window}-sample windows"
            )));
        }
        raw.extend(raw_inputs(&split, frame, channels));
        raw_targets.extend(targets(&split, target, window));
        input_of.extend(std::iter::repeat_n(position, split.ids.len()));
    }
    Ok(Pooled {
        raw,
        targets: raw_targets,
        samples,
        input_of,
    })
}

/// Adapted training's inputs: the labelled sources, which train as usual, and the other
/// domains', read for their inputs alone (their labels never reach the target set).
fn split_by_sources<'a>(
    inputs: Vec<&'a InputArtifacts>,
    sources: &[f64],
) -> Result<(Vec<&'a InputArtifacts>, Vec<&'a InputArtifacts>), StageError> {
    let (mut labelled, mut unlabelled) = (Vec::new(), Vec::new());
    for input in inputs {
        if sources.contains(&input_domain(input)?) {
            labelled.push(input);
        } else {
            unlabelled.push(input);
        }
    }
    if labelled.is_empty() {
        let sources: Vec<String> = sources.iter().map(|d| domain_label(*d)).collect();
        return Err(StageError::bad_input(format!(
            "none of the gathered domains is a source [{}]",
            sources.join(", ")
        )));
    }
    Ok((labelled, unlabelled))
}

/// Trains `architecture` on the gathered segmentations' training splits (with an adaptation
/// plan, the sources' labelled and the other domains' unlabelled) and writes the model file
/// and the epoch history.
#[allow(clippy::too_many_arguments)]
pub(super) fn run_training_with(
    ctx: &mut StageContext<'_>,
    mut architecture: Architecture,
    target: Target,
    frame: InputFrame,
    channels: Vec<String>,
    window: usize,
    adaptation: Option<AdaptationPlan>,
) -> Result<(), StageError> {
    let cfg = train_config(ctx)?;
    let device_name = ctx.string("device")?.to_owned();
    let device = xslider_models::device::pick(&device_name).map_err(StagesError::from)?;
    let sets = training_sets(
        ctx,
        &mut architecture,
        (target, frame),
        &channels,
        window,
        adaptation.as_ref(),
    )?;
    if let Some(plan) = &adaptation {
        ctx.metric("source_domains", plan.sources.len() as f64);
        ctx.metric("target_domains", sets.unlabelled_domains as f64);
        if let Some(t) = &sets.target {
            ctx.metric("target_sequences", t.len() as f64);
        }
    }
    let (mut model, mut params) = architecture.build(cfg.seed, &device);
    let outcome = fit_recording_epochs(
        ctx,
        (model.as_mut(), &mut params),
        &architecture,
        &sets,
        adaptation.as_ref(),
        &cfg,
    )?;
    let card = ModelCard {
        architecture,
        target,
        input_frame: frame,
        normalisation: sets.normalisation,
        target_scale: model.target_scale(),
        window,
        samples: sets.samples,
        domain_index: sets.domain_index,
        training: TrainingSummary {
            config: cfg,
            epochs_run: outcome.epochs_run,
            best_epoch: outcome.best_epoch,
            best_validation_loss: outcome.best_loss,
            stopped_early: outcome.stopped_early,
            train_sequences: outcome.train_sequences,
            validation_sequences: outcome.validation_sequences,
        },
    };
    let path = ctx.create_output("model");
    save_model(&path, &card, &params)?;
    let path = ctx.create_output("history");
    write_table(&path, &history_table(&outcome.history)?)?;
    Ok(())
}

/// What a training reads: the labelled set, the unlabelled target set where the plan adapts
/// to one, and how the inputs were normalised and indexed.
struct TrainingSets {
    data: SequenceSet,
    target: Option<SequenceSet>,
    normalisation: InputNormalisation,
    domain_index: Option<DomainIndex>,
    samples: usize,
    unlabelled_domains: usize,
}

/// The training sets of the gathered inputs. With CIDA's index the architecture takes one
/// more input channel.
fn training_sets(
    ctx: &StageContext<'_>,
    architecture: &mut Architecture,
    (target, frame): (Target, InputFrame),
    channels: &[String],
    window: usize,
    adaptation: Option<&AdaptationPlan>,
) -> Result<TrainingSets, StageError> {
    let inputs: Vec<&InputArtifacts> = ctx.input("segments")?.iter().collect();
    let (labelled, unlabelled) = match adaptation {
        None => (inputs, Vec::new()),
        Some(plan) => split_by_sources(inputs, &plan.sources)?,
    };
    let unlabelled_domains = distinct_domains(unlabelled.iter().copied())?.len();
    let pooled = pooled_splits(&labelled, frame, channels, target, window)?;
    let samples = pooled.samples;
    if samples == 0 {
        return Err(StageError::bad_input(
            "the training splits hold no sequence",
        ));
    }
    let normalisation = normalisation_of(&pooled.raw, channels, frame);
    // CIDA's encoder takes the domain index: one more input channel, mapped onto [0, 1] over
    // every gathered domain, labelled or not.
    let domain_index = match adaptation {
        Some(plan) if plan.method.indexed() => {
            let domains = distinct_domains(labelled.iter().chain(&unlabelled).copied())?;
            let index = DomainIndex {
                first: domains[0],
                last: domains[domains.len() - 1],
            };
            if let Architecture::Tracker(config) = architecture {
                config.channels += 1;
                config.domain_index = true;
            }
            Some(index)
        }
        _ => None,
    };
    // Normalised inputs, with the index channel where the model takes one.
    let model_values =
        |pooled: &Pooled, inputs: &[&InputArtifacts]| -> Result<Vec<f32>, StageError> {
            let values = normalise(&pooled.raw, &normalisation);
            match &domain_index {
                None => Ok(values),
                Some(index) => {
                    let u = pooled
                        .input_of
                        .iter()
                        .map(|&i| Ok(index.of(input_domain(inputs[i])?)))
                        .collect::<Result<Vec<f32>, StageError>>()?;
                    Ok(with_domain_index(
                        &values,
                        channels.len(),
                        pooled.samples,
                        &u,
                    ))
                }
            }
        };
    let model_channels = channels.len() + usize::from(domain_index.is_some());
    let values = model_values(&pooled, &labelled)?;
    let data = SequenceSet::new(
        model_channels,
        samples,
        samples / window,
        values,
        pooled.targets,
    )
    .map_err(StagesError::from)?;
    let target_data = match adaptation {
        Some(plan) if plan.method.uses_targets() => {
            let pooled = pooled_splits(&unlabelled, frame, channels, target, window)?;
            if pooled.samples == 0 {
                return Err(StageError::bad_input(
                    "the unlabelled domains' training splits hold no sequence to adapt to",
                ));
            }
            if pooled.samples != samples {
                return Err(StageError::bad_input(format!(
                    "source sequences have {samples} samples, target sequences {}",
                    pooled.samples
                )));
            }
            let n = pooled.input_of.len();
            let states = samples / window;
            Some(
                SequenceSet::new(
                    model_channels,
                    samples,
                    states,
                    model_values(&pooled, &unlabelled)?,
                    vec![0.0; n * states * 2],
                )
                .map_err(StagesError::from)?,
            )
        }
        _ => None,
    };
    Ok(TrainingSets {
        data,
        target: target_data,
        normalisation,
        domain_index,
        samples,
        unlabelled_domains,
    })
}

/// Fits the model with the plan's objective (none for augmentation), checkpointing in the
/// work directory, and records the training's cost and ending as metrics.
fn fit_recording_epochs(
    ctx: &mut StageContext<'_>,
    (model, params): (&mut dyn SequenceModel, &mut Params),
    architecture: &Architecture,
    sets: &TrainingSets,
    adaptation: Option<&AdaptationPlan>,
    cfg: &TrainConfig,
) -> Result<TrainOutcome, StageError> {
    let (data, target_data, normalisation) = (&sets.data, &sets.target, &sets.normalisation);
    // The work directory is per cache key (inputs, parameters, seed, version), so this only
    // guards against a checkpoint left by other code under the same key.
    let fingerprint = match adaptation {
        None => xslider_store::hash_bytes(
            &serde_json::to_vec(&(architecture, cfg, normalisation, data.len()))
                .expect("serialises"),
        ),
        Some(plan) => xslider_store::hash_bytes(
            &serde_json::to_vec(&(
                architecture,
                cfg,
                normalisation,
                data.len(),
                plan,
                target_data.as_ref().map(|t| t.len()),
            ))
            .expect("serialises"),
        ),
    }
    .to_string();
    std::fs::create_dir_all(ctx.work_dir())?;
    let checkpoint_path = ctx.work_dir().join("checkpoint.safetensors");
    let epochs = cfg.epochs;
    let (outcome, epoch_seconds): (TrainOutcome, Vec<(usize, f64)>) = {
        let mut hooks = StageHooks {
            ctx,
            epochs,
            epoch_started: std::time::Instant::now(),
            epoch_seconds: Vec::new(),
            adapted: target_data.is_some(),
        };
        // Augmentation trains on the sources alone: no target set, no objective.
        let mut objective: Option<Box<dyn xslider_models::adapt::AdaptationObjective>> =
            match adaptation {
                Some(plan) if plan.method.indexed() => Some(Box::new(DomainDiscriminator::new(
                    DomainDiscriminatorConfig {
                        seed: cfg.seed,
                        ..plan.discriminator.clone()
                    },
                ))),
                Some(plan) if plan.method.uses_targets() => Some(Box::new(
                    xslider_models::adapt::JointOt::new(plan.ot.clone()),
                )),
                _ => None,
            };
        let with = target_data
            .as_ref()
            .zip(objective.as_deref_mut())
            .map(|(target, objective)| train::Adaptation {
                target,
                objective,
                target_batch_share: adaptation.map_or(1.0, |plan| plan.target_batch_share),
            });
        train::fit_with(
            model,
            params,
            data,
            with,
            cfg,
            &fingerprint,
            Some(&checkpoint_path),
            &mut hooks,
        )
        .map(|outcome| (outcome, hooks.epoch_seconds))
        .map_err(StagesError::from)?
    };
    if let Some(epoch) = outcome.resumed_from_epoch {
        tracing::info!(epoch, "resumed from checkpoint");
    }
    // Training cost, of the epochs this execution ran (a resumed one did not see the others).
    if !epoch_seconds.is_empty() {
        let total: f64 = epoch_seconds.iter().map(|(_, s)| s).sum();
        ctx.metric("epoch_time_s", total / epoch_seconds.len() as f64);
        if outcome.resumed_from_epoch.is_none() {
            let to_best: f64 = epoch_seconds
                .iter()
                .filter(|(e, _)| *e <= outcome.best_epoch)
                .map(|(_, s)| s)
                .sum();
            ctx.metric("time_to_best_epoch_s", to_best);
        }
    }
    ctx.metric("epochs_run", outcome.epochs_run as f64);
    ctx.metric("best_epoch", outcome.best_epoch as f64);
    // 1: training ended on the plateau of the validation loss (early stopping), 0: on the cap.
    ctx.metric("stopped_early", f64::from(u8::from(outcome.stopped_early)));
    ctx.metric("best_validation_loss", outcome.best_loss);
    ctx.metric("train_sequences", outcome.train_sequences as f64);
    ctx.metric("validation_sequences", outcome.validation_sequences as f64);
    ctx.metric("parameters", params.count() as f64);
    Ok(outcome)
}

//! `adapt-tracker`: the tracker trained on labelled source domains and adapted to the others.

use super::*;

/// `adapt-tracker`: the tracker trained on labelled source domains and adapted to the other
/// gathered domains, whose labels it never reads.
pub struct AdaptTracker;

impl Stage for AdaptTracker {
    fn reads_axes(&self) -> &'static [&'static str] {
        // The domains' values: which are labelled, CIDA's index.
        &["domain"]
    }
    fn kind(&self) -> &'static str {
        "adapt-tracker"
    }
    fn resources(&self, params: &xslider_pipeline::Params) -> Resources {
        model_resources(params, 240)
    }
    fn version(&self) -> u32 {
        // 2: CIDA and PCIDA; the objective's share of the loss per epoch.
        // 3: the discriminator's loss weighs every domain the same by default.
        // 4: half as many target sequences as source ones per step by default.
        // 5: the regressor's products on the own kernels instead of matrixmultiply (other bits).
        // 6: g_loc's windows share their zero rows; its weight gradients sum in other blocks.
        // 7: g_loc's wide layers run Winograd's F(4, 3) tiles (other bits).
        7
    }
    fn doc(&self) -> &'static str {
        "The deep inertial tracker trained on the labelled source domains (`sources`, values of the gathered segmentations' `domain` axis) and adapted to the other domains' unlabelled training sequences: `method: ot` by the paper's Algorithm 1 (the debiased Sinkhorn divergence on DeepJDOT's joint cost), `cida` and `pcida` by a discriminator regressing the domain index the encoder also takes; `method: augment` is the multi-domain augmentation baseline on the sources alone. Normalisation and model selection use the sources' data only."
    }
    fn params(&self) -> Vec<ParamSpec> {
        let mut params = TrainTracker.params();
        let defaults = xslider_models::adapt::JointOtConfig::default();
        let discriminator = DomainDiscriminatorConfig::default();
        params.extend([
            ParamSpec::choice(
                "method",
                &["augment", "ot", "cida", "pcida"],
                "augment: the pooled sources alone; ot: optimal-transport adaptation to the other domains; cida, pcida: a discriminator regresses the domain index the encoder also takes (PCIDA: its mean and variance)",
            )
            .default_str("ot"),
            ParamSpec::list(
                "sources",
                ParamType::Int {
                    min: None,
                    max: None,
                },
                "the labelled domains; every other gathered domain is an unlabelled target (or give `labelled`)",
            )
            .default_value(ParamValue::List(Vec::new())),
            ParamSpec::int(
                "labelled",
                "the paper's protocol: the k lowest gathered domains are labelled (0: use `sources`)",
            )
            .default_int(0)
            .range(Some(0.0), None),
            ParamSpec::float("alpha", "weight of the latent distance in the joint cost")
                .default_float(defaults.alpha)
                .range(Some(0.0), None),
            ParamSpec::float(
                "lambda_t",
                "weight of the transported target loss in the joint cost",
            )
            .default_float(defaults.lambda_t)
            .range(Some(0.0), None),
            ParamSpec::float(
                "epsilon_relative",
                "Sinkhorn's epsilon as a share of each batch's mean cross cost",
            )
            .default_float(defaults.epsilon_relative)
            .range(Some(1e-6), None),
            ParamSpec::int(
                "ot_points",
                "states of each batch that take part (every k-th, time major)",
            )
            .default_int(defaults.max_points as i64)
            .range(Some(2.0), None),
            ParamSpec::float(
                "target_batch_share",
                "target sequences per step (OT, CIDA, PCIDA) as a share of batch_size, rounded up: the transport and the discriminator draw at most ot_points / discriminator_points states from them; 1 gives equal batches as DeepJDOT's reference",
            )
            .default_float(xslider_models::adapt::DEFAULT_TARGET_BATCH_SHARE)
            .range(Some(1e-6), None),
            ParamSpec::int("ot_iterations", "Sinkhorn iterations per problem at most")
                .default_int(defaults.max_iterations as i64)
                .range(Some(1.0), None),
            ParamSpec::float("ot_weight", "weight of the divergence in the loss")
                .default_float(defaults.weight)
                .range(Some(0.0), None),
            ParamSpec::choice(
                "debias",
                &["joint", "latents"],
                "the self problems on the joint points, or on the latents alone",
            )
            .default_str("joint"),
            ParamSpec::float(
                "cida_weight",
                "CIDA's lambda: the encoder minimises the source loss minus this times the discriminator's loss",
            )
            .default_float(discriminator.weight)
            .range(Some(0.0), None),
            ParamSpec::int("discriminator_hidden", "width of the discriminator's hidden layers")
                .default_int(discriminator.hidden as i64)
                .range(Some(1.0), None),
            ParamSpec::int("discriminator_layers", "hidden layers of the discriminator")
                .default_int(discriminator.hidden_layers as i64)
                .range(Some(0.0), None),
            ParamSpec::float(
                "discriminator_learning_rate",
                "the discriminator's Adam learning rate",
            )
            .default_float(discriminator.learning_rate)
            .range(Some(0.0), None),
            ParamSpec::int(
                "discriminator_steps",
                "discriminator updates per training step",
            )
            .default_int(discriminator.steps as i64)
            .range(Some(0.0), None),
            ParamSpec::int(
                "discriminator_points",
                "states of each batch the discriminator sees (every k-th, time major)",
            )
            .default_int(discriminator.max_points as i64)
            .range(Some(1.0), None),
            ParamSpec::choice(
                "discriminator_balance",
                &["domains", "source-and-target"],
                "how the discriminator's loss weighs states: every domain the same (as the reference's one batch per domain), or the source group's and the target group's means averaged",
            )
            .default_str("domains"),
            ParamSpec::float(
                "log_variance_min",
                "PCIDA: the lowest log-variance of the index the discriminator may predict",
            )
            .default_float(discriminator.log_variance[0]),
            ParamSpec::float(
                "log_variance_max",
                "PCIDA: the highest",
            )
            .default_float(discriminator.log_variance[1]),
        ]);
        params
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![InputSpec {
            name: "segments",
            arity: Arity::Many,
            doc: "`segmentation` nodes gathered over `domain`: the sources' training splits are labelled, the others' are not",
        }]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        model_outputs()
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let (config, channels, target) = tracker_setup(ctx)?;
        let window = config.window;
        let method = match ctx.string("method")? {
            "augment" => AdaptationMethod::Augment,
            "cida" => AdaptationMethod::Cida,
            "pcida" => AdaptationMethod::Pcida,
            _ => AdaptationMethod::Ot,
        };
        let mut sources: Vec<f64> = ctx.floats("sources")?.to_vec();
        let labelled = ctx.int("labelled")? as usize;
        match (sources.is_empty(), labelled) {
            (true, 0) => {
                return Err(StageError::bad_input(
                    "no labelled domain: give `sources` (domains) or `labelled` (how many of the lowest)",
                ))
            }
            (false, k) if k > 0 => {
                return Err(StageError::bad_input(
                    "`sources` and `labelled` each choose the labelled domains; give one",
                ))
            }
            (true, k) => {
                let domains = distinct_domains(ctx.input("segments")?)?;
                if k > domains.len() {
                    return Err(StageError::bad_input(format!(
                        "`labelled: {k}` but only {} domains are gathered",
                        domains.len()
                    )));
                }
                sources = domains[..k].to_vec();
            }
            _ => {}
        }
        let plan = AdaptationPlan {
            method,
            sources,
            ot: xslider_models::adapt::JointOtConfig {
                alpha: ctx.float("alpha")?,
                lambda_t: ctx.float("lambda_t")?,
                epsilon_relative: ctx.float("epsilon_relative")?,
                epsilon: None,
                max_points: ctx.int("ot_points")? as usize,
                max_iterations: ctx.int("ot_iterations")? as usize,
                debias_latents_only: ctx.string("debias")? == "latents",
                weight: ctx.float("ot_weight")?,
            },
            discriminator: DomainDiscriminatorConfig {
                probabilistic: method == AdaptationMethod::Pcida,
                weight: ctx.float("cida_weight")?,
                hidden: ctx.int("discriminator_hidden")? as usize,
                hidden_layers: ctx.int("discriminator_layers")? as usize,
                learning_rate: ctx.float("discriminator_learning_rate")?,
                steps: ctx.int("discriminator_steps")? as usize,
                max_points: ctx.int("discriminator_points")? as usize,
                balance: match ctx.string("discriminator_balance")? {
                    "domains" => DomainBalance::Domains,
                    _ => DomainBalance::SourceAndTarget,
                },
                log_variance: [
                    ctx.float("log_variance_min")?,
                    ctx.float("log_variance_max")?,
                ],
                seed: 0,
            },
            target_batch_share: ctx.float("target_batch_share")?,
        };
        let [lo, hi] = plan.discriminator.log_variance;
        if lo.partial_cmp(&hi) != Some(std::cmp::Ordering::Less) {
            return Err(StageError::bad_input(format!(
                "log_variance_min {} must be below log_variance_max {}",
                plan.discriminator.log_variance[0], plan.discriminator.log_variance[1]
            )));
        }
        ctx.metric("adapted", f64::from(u8::from(method.uses_targets())));
        run_training_with(
            ctx,
            Architecture::Tracker(config),
            target,
            InputFrame::Sensor,
            channels,
            window,
            Some(plan),
        )
    }
}

//! `kubm bridge serve` (the reference bridge around the simulator) and
//! `kubm bridge stream` (plans from a model to a bridge, with the monitor and
//! replanning), each on its own tokio runtime.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};

use kubm::bridge::client::{
    BridgeError, ClientTls, SessionEnd, StreamConfig, StreamEvent, StreamReport, quantile, stream,
};
use kubm::bridge::safety::{SafetyConfig, ViolationPolicy};
use kubm::bridge::server::SimBridgeConfig;
use kubm::monitor::MonitorConfig;
use kubm::plan::Planner;
use kubm::sim::tasks::TaskKind;
use kubm::viz::rerun_log;

use super::common::{ScenarioArg, TaskArg, command_line, write_text};

#[derive(Subcommand)]
pub enum BridgeCommand {
    /// A reference bridge: the built-in simulator as the robot, behind the full protocol.
    #[command(
        after_help = "Examples:\n  kubm bridge serve --sim open --listen 127.0.0.1:50051 --token secret\n  \
                      kubm bridge serve --sim relocate --scenario perturb --at 15 --token secret --clamp\n  \
                      kubm bridge serve --sim open --token secret --tls-cert bridge.pem --tls-key bridge.key"
    )]
    Serve(ServeArgs),
    /// Stream a model's plans to a bridge, monitor the tracked points, replan.
    #[command(
        after_help = "Examples:\n  kubm bridge stream --model models/open/kubm --endpoint http://127.0.0.1:50051 --token secret --record run.mcap --save-rrd run.rrd\n  \
                      kubm bridge stream --model models/open/kubm --endpoint https://robot-pc:50051 --token secret --tls-ca ca.pem --rerun"
    )]
    Stream(StreamArgs),
    /// Record demonstrations through a bridge: episodes its own controller
    /// drives (a scripted expert, a teleoperator), as a recording.
    #[command(
        after_help = "Examples:\n  kubm bridge record --endpoint http://127.0.0.1:50051 --token secret --episodes 50 --seed 0 --out demos.mcap --test-fraction 0.2\n  \
                      kubm bridge record --endpoint http://127.0.0.1:50051 --token secret --episodes 10 --seed 1000 --perturb object@60 --out perturbed.mcap"
    )]
    Record(RecordArgs),
    /// Closed-loop evaluation through a bridge that resets: a model open loop
    /// and with replanning (and the bridge's own controller) on the same
    /// scenes, nominal or perturbed, scored like `kubm eval`.
    #[command(
        after_help = "Examples:\n  kubm bridge eval --model models/adroit-relocate/kubm --endpoint http://127.0.0.1:50051 --token secret --episodes 30 --seed 1000 --out results/adroit\n  \
                      kubm bridge eval --model models/adroit-relocate/kubm --token secret --episodes 30 --seed 1000 --perturb goal@60 --expert --out results/adroit-goal"
    )]
    Eval(EvalArgs),
    /// Write the simulated robot (limits, start state, first tracked points) as JSON,
    /// for a bridge written elsewhere to present (bridges/python --dry-run).
    #[command(after_help = "Examples:\n  kubm bridge describe --sim open --out robot.json")]
    Describe(DescribeArgs),
}

/// The simulated robot: which task and scene.
#[derive(Args)]
pub struct SimArgs {
    /// Built-in task the simulated robot does.
    #[arg(long, value_enum)]
    sim: TaskArg,
    #[arg(long, value_enum, default_value = "nominal")]
    scenario: ScenarioArg,
    #[arg(long, default_value_t = 15)]
    at: usize,
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    #[arg(long, default_value_t = 100)]
    steps: usize,
}

impl SimArgs {
    fn config(&self, token: String) -> SimBridgeConfig {
        SimBridgeConfig {
            scenario: self.scenario.at(self.at),
            seed: self.seed,
            steps: self.steps,
            ..SimBridgeConfig::new(TaskKind::from(self.sim), token)
        }
    }
}

#[derive(Args)]
pub struct ServeArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// Address to listen on (port 0: any free port; the address is printed).
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: String,
    /// Shared secret clients must present (or KUBM_BRIDGE_TOKEN).
    #[arg(long, env = "KUBM_BRIDGE_TOKEN")]
    token: String,
    /// Hold when nothing comes from the client for this long (seconds).
    #[arg(long, default_value_t = 0.3)]
    watchdog_secs: f64,
    /// Clamp plans that break a limit (where clamping can fix it) instead of refusing them.
    #[arg(long)]
    clamp: bool,
    /// Serve over TLS with this certificate chain (PEM; with --tls-key).
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The certificate's private key (PEM).
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
}

#[derive(Args)]
pub struct RecordArgs {
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    endpoint: String,
    /// Shared secret of the bridge (or KUBM_BRIDGE_TOKEN).
    #[arg(long, env = "KUBM_BRIDGE_TOKEN")]
    token: String,
    /// Episodes to record.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    episodes: u32,
    /// Episode i is the scene of seed S + i.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The recording to write (MCAP).
    #[arg(long)]
    out: PathBuf,
    /// The share of the episodes (the last ones) marked as test episodes.
    #[arg(long, default_value_t = 0.0, value_parser = parse_fraction)]
    test_fraction: f64,
    /// What the bridge's task does to each scene, as KIND@TICK (object@40,
    /// goal@60, blackout@30+10 for 10 ticks); repeatable.
    #[arg(long, value_parser = parse_perturbation)]
    perturb: Vec<kubm::bridge::proto::Perturbation>,
    /// The task name the episodes get (default: the one the bridge says).
    #[arg(long)]
    task: Option<String>,
    /// Give up on an episode that runs past this many ticks.
    #[arg(long, default_value_t = MAX_EPISODE_TICKS.into())]
    max_ticks: u64,
    /// Connect over TLS, trusting this CA for the bridge's certificate (PEM).
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// The name the bridge's certificate must be for (default: the endpoint's host).
    #[arg(long, requires = "tls_ca")]
    tls_domain: Option<String>,
}

#[derive(Args)]
pub struct EvalArgs {
    /// K-UBM model folder (a `monitor.toml` beside or inside it sets the
    /// monitor).
    #[arg(long)]
    model: PathBuf,
    /// A KODex model folder to evaluate open loop as well.
    #[arg(long)]
    kodex: Option<PathBuf>,
    /// Also evaluate the per-step mean of the commands of this recording's
    /// train episodes, sent open loop whatever the scene (the baseline a
    /// learned planner has to beat).
    #[arg(long)]
    mean_of: Option<PathBuf>,
    /// A reactive baseline folder (`kubm train-reactive`, on the flow
    /// autoencoder of --model) to evaluate as well: a new chunk of commands
    /// every chunk steps from the last two observations. Repeatable.
    #[arg(long)]
    reactive: Vec<PathBuf>,
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    endpoint: String,
    /// Shared secret of the bridge (or KUBM_BRIDGE_TOKEN).
    #[arg(long, env = "KUBM_BRIDGE_TOKEN")]
    token: String,
    /// Episodes per policy; episode i is the scene of seed S + i.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    episodes: u32,
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// What the bridge's task does to each scene, as KIND@TICK (object@60,
    /// goal@60, blackout@30+10); none: the nominal scenario.
    #[arg(long, value_parser = parse_perturbation)]
    perturb: Vec<kubm::bridge::proto::Perturbation>,
    /// Replan threshold (the monitor metric's unit; default: monitor.toml's or 8 px).
    #[arg(long)]
    threshold: Option<f64>,
    /// Also run the bridge's own controller on the same scenes (the reference row).
    #[arg(long)]
    expert: bool,
    /// Give up on an episode that runs past this many ticks.
    #[arg(long, default_value_t = MAX_EPISODE_TICKS.into())]
    max_ticks: u64,
    /// Clamp a plan that leaves a limit into it (and rate-limit it) before
    /// sending, instead of refusing it; jerk, non-finite values and too large
    /// a first step are still refused.
    #[arg(long)]
    clamp: bool,
    /// Steps per plan, cut to the bridge's episode (default: all of it).
    #[arg(long, default_value_t = MAX_EPISODE_TICKS, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    horizon: u32,
    /// Folder for report.md, scores.csv and run.json.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
pub struct DescribeArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// JSON file to write.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
pub struct StreamArgs {
    /// K-UBM model folder (a `monitor.toml` beside or inside it sets the
    /// monitor).
    #[arg(long)]
    model: PathBuf,
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    endpoint: String,
    /// Shared secret of the bridge (or KUBM_BRIDGE_TOKEN).
    #[arg(long, env = "KUBM_BRIDGE_TOKEN")]
    token: String,
    /// Write what came back (joints, commands, tracks; replans, refusals,
    /// clamps and holds in the metadata) as a recording `kubm view` opens.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Replan threshold (the monitor metric's unit; default: monitor.toml's or 8 px).
    #[arg(long)]
    threshold: Option<f64>,
    /// Stop after this many control ticks at most.
    #[arg(long, default_value_t = 300)]
    max_ticks: u64,
    /// Largest distance of a plan's first point from the joints (from the
    /// last command where the robot takes position targets), per joint
    /// (default: the robot's, else 0.2); at most the robot's.
    #[arg(long, value_parser = parse_positive)]
    max_first_step: Option<f64>,
    /// Steps per plan (default: 100, or the robot's longest plan if
    /// shorter); at most the robot's.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    horizon: Option<u32>,
    /// Clamp a plan that leaves a limit into it (and rate-limit it) before
    /// sending, instead of refusing it; jerk, non-finite values and too large
    /// a first step are still refused.
    #[arg(long)]
    clamp: bool,
    /// Start a new episode of the bridge's task first, the scene of this
    /// seed (a bridge that can reset: a simulator).
    #[arg(long)]
    reset_seed: Option<u64>,
    /// With --reset-seed: what the bridge's task does to the scene, as
    /// KIND@TICK (object@40, goal@60, blackout@30+10 for 10 ticks); repeatable.
    #[arg(long, requires = "reset_seed", value_parser = parse_perturbation)]
    perturb: Vec<kubm::bridge::proto::Perturbation>,
    /// Connect over TLS, trusting this CA for the bridge's certificate (PEM;
    /// the endpoint is then https://).
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// The name the bridge's certificate must be for (default: the endpoint's host).
    #[arg(long, requires = "tls_ca")]
    tls_domain: Option<String>,
    /// Clear a stop latched at the bridge (by Ctrl-C or another client) before
    /// planning: say so only when it is safe for the robot to move.
    #[arg(long)]
    clear_stop: bool,
    /// Log the session to Rerun as it runs, into this .rrd file.
    #[arg(long, conflicts_with = "rerun")]
    save_rrd: Option<PathBuf>,
    /// Log the session to a Rerun viewer as it runs (spawned if none is running).
    #[arg(long)]
    rerun: bool,
}

/// The longest episode `kubm bridge eval` and `kubm tune --bridge` follow by
/// default, in ticks: plans as long as that are cut to the bridge's episode.
const MAX_EPISODE_TICKS: u32 = 10_000;

/// The shortest token `kubm bridge serve` accepts.
const MIN_TOKEN_CHARS: usize = 6;
/// The longest watchdog `kubm bridge serve` accepts, seconds: beyond it a
/// silent client would leave the robot moving for too long.
const MAX_WATCHDOG_SECS: f64 = 5.0;

fn read_pem(flag: &str, path: &std::path::Path) -> Result<Vec<u8>> {
    let pem = std::fs::read(path).with_context(|| format!("{flag} {}", path.display()))?;
    if !pem.windows(11).any(|w| w == b"-----BEGIN ") {
        bail!(
            "{flag} {}: expected a PEM file (-----BEGIN ...)",
            path.display()
        );
    }
    Ok(pem)
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

pub fn run(cmd: BridgeCommand, quiet: bool) -> Result<()> {
    match cmd {
        BridgeCommand::Serve(a) => serve(a, quiet),
        BridgeCommand::Stream(a) => stream_cmd(a, quiet),
        BridgeCommand::Record(a) => record_cmd(a, quiet),
        BridgeCommand::Eval(a) => eval_cmd(a, quiet),
        BridgeCommand::Describe(a) => {
            let file = kubm::bridge::server::describe_sim(&a.sim.config(String::new()));
            let json = serde_json::to_string_pretty(&file)?;
            write_text(&a.out, &json)?;
            if !quiet {
                outln!(
                    "wrote {} ({} joints, {} tracked points)",
                    a.out.display(),
                    file.joints.len(),
                    file.points_px.len()
                )?;
            }
            Ok(())
        }
    }
}

fn serve(a: ServeArgs, quiet: bool) -> Result<()> {
    use std::io::Write;
    if a.token.chars().count() < MIN_TOKEN_CHARS {
        bail!(
            "--token: {} characters is too short to keep clients out (at least {MIN_TOKEN_CHARS})",
            a.token.chars().count()
        );
    }
    if !(a.watchdog_secs.is_finite()
        && a.watchdog_secs > 0.0
        && a.watchdog_secs <= MAX_WATCHDOG_SECS)
    {
        bail!(
            "--watchdog-secs {}: expected a number of seconds above 0 and at most {MAX_WATCHDOG_SECS}",
            a.watchdog_secs
        );
    }
    let cfg = SimBridgeConfig {
        watchdog_secs: a.watchdog_secs,
        safety: safety_for(a.clamp),
        ..a.sim.config(a.token.clone())
    };
    let (task, scenario) = (cfg.task, cfg.scenario);
    let tls = match (&a.tls_cert, &a.tls_key) {
        (Some(cert), Some(key)) => Some(kubm::bridge::server::ServerTls {
            cert_pem: read_pem("--tls-cert", cert)?,
            key_pem: read_pem("--tls-key", key)?,
        }),
        _ => None,
    };
    runtime()?.block_on(async move {
        let listener = tokio::net::TcpListener::bind(&a.listen)
            .await
            .with_context(|| format!("--listen {}: cannot bind", a.listen))?;
        let addr = listener.local_addr()?;
        if !addr.ip().is_loopback() && tls.is_none() {
            eprintln!(
                "warning: listening on {addr} without TLS: the token and every plan cross the network in the clear (--tls-cert/--tls-key)"
            );
        }
        if !quiet {
            outln!(
                "listening on {addr} ({} simulator, {}{})",
                task.name(),
                scenario.name(),
                if tls.is_some() { ", TLS" } else { "" }
            )?;
            std::io::stdout().flush()?;
        }
        kubm::bridge::server::serve(listener, cfg, tls.as_ref(), async {
            let _ = tokio::signal::ctrl_c().await;
        })
        .await
        .context("the bridge server stopped")
    })
}

fn record_cmd(a: RecordArgs, quiet: bool) -> Result<()> {
    let tls = client_tls(&a.endpoint, a.tls_ca.as_deref(), a.tls_domain.as_ref())?;
    let cfg = kubm::bridge::record::RecordConfig {
        endpoint: a.endpoint.clone(),
        token: a.token.clone(),
        tls,
        episodes: a.episodes as usize,
        seed: a.seed,
        test_fraction: a.test_fraction,
        perturbations: a.perturb.clone(),
        task: a.task.clone(),
        heartbeat_secs: 0.1,
        silence_secs: 5.0,
        max_ticks: a.max_ticks,
    };
    let started = std::time::Instant::now();
    let mut report = |i: usize, ep: &kubm::recording::Episode| {
        if !quiet {
            let _ = outln!(
                "episode {}/{} (seed {}): {} steps, {} ({:.1} s)",
                i + 1,
                a.episodes,
                ep.meta.seed,
                ep.len(),
                if ep.meta.success { "success" } else { "fail" },
                started.elapsed().as_secs_f64()
            );
        }
    };
    let episodes = runtime()?
        .block_on(kubm::bridge::record::record(&cfg, &mut report))
        .with_context(|| format!("recording from {}", a.endpoint))?;
    let info = std::collections::BTreeMap::from([
        ("command".to_string(), command_line()),
        ("bridge".to_string(), a.endpoint.clone()),
    ]);
    kubm::recording::write_recording(
        &a.out,
        &episodes,
        &kubm::recording::TopicMap::default(),
        &info,
    )?;
    let ok = episodes.iter().filter(|e| e.meta.success).count();
    if !quiet {
        outln!(
            "wrote {} episodes to {} ({ok}/{} successful by the task's rule)",
            episodes.len(),
            a.out.display(),
            episodes.len()
        )?;
    }
    Ok(())
}

fn eval_cmd(a: EvalArgs, quiet: bool) -> Result<()> {
    use kubm::bridge::eval::{expert_runs, run_episodes};
    use kubm::eval::closed_loop::score_runs;
    use kubm::monitor::PlanSource as _;
    if a.endpoint.starts_with("https://") {
        bail!(
            "--endpoint {}: bridge eval speaks plain gRPC on a trusted link (loopback)",
            a.endpoint
        );
    }
    let loaded = kubm::model::load_model(&a.model)?;
    let planner = Planner::from_model(&loaded)?;
    let (base, monitor_toml) = super::common::model_monitor(&a.model, loaded.meta.d_q)?;
    let monitor = super::common::monitor_settings(base, a.threshold, None, loaded.meta.d_q)?;
    if !quiet {
        eprintln!("{}", super::common::monitor_origin(monitor_toml.as_deref()));
    }
    // Plans as long as the bridge's episode (the stream cuts them to it).
    let monitor = MonitorConfig {
        horizon: a.horizon as usize,
        ..monitor
    };
    let open_cfg = MonitorConfig {
        replan: false,
        replan_on_goal_change: false,
        ..monitor.clone()
    };
    let kodex = a
        .kodex
        .as_deref()
        .map(kubm::eval::open_loop::KodexModel::load)
        .transpose()?;
    let template = |monitor: MonitorConfig| {
        stream_template(
            &a.endpoint,
            &a.token,
            &loaded.meta,
            monitor,
            a.clamp,
            a.max_ticks,
        )
    };
    let (kind, scenario) = scenario_of(&a.perturb);
    let started = std::time::Instant::now();
    let rt = runtime()?;
    let mut scores = Vec::new();
    let task = loaded.meta.task.clone();
    let say = |label: &str, i: usize, success: bool, triggers: usize| {
        if !quiet {
            let _ = outln!(
                "{label} episode {}/{}: {}, {triggers} triggers ({:.0} s)",
                i + 1,
                a.episodes,
                if success { "success" } else { "fail" },
                started.elapsed().as_secs_f64()
            );
        }
    };
    let mut policies: Vec<(&str, &dyn kubm::monitor::PlanSource, MonitorConfig)> = vec![
        ("kubm open loop", &planner, open_cfg.clone()),
        ("kubm + replan", &planner, monitor.clone()),
    ];
    if let Some(k) = &kodex {
        policies.push(("kodex open loop", k, open_cfg.clone()));
    }
    let mean = match &a.mean_of {
        Some(path) => {
            let r = kubm::recording::read_recording(path, &Default::default())?;
            let train: Vec<_> = r
                .episodes
                .iter()
                .filter(|e| e.meta.split == kubm::recording::Split::Train)
                .collect();
            let mean = kubm::eval::mean_plan::MeanCommands::new(&train).with_context(|| {
                format!(
                    "--mean-of {}: no train episodes with commands of one size",
                    path.display()
                )
            })?;
            if mean.d_q() != loaded.meta.d_q {
                bail!(
                    "--mean-of {}: commands of {} joints, the model has {}",
                    path.display(),
                    mean.d_q(),
                    loaded.meta.d_q
                );
            }
            Some(mean)
        }
        None => None,
    };
    if let Some(m) = &mean {
        policies.push(("mean of training commands", m, open_cfg.clone()));
    }
    let reactive: Vec<kubm::plan::reactive::ReactivePolicy> = a
        .reactive
        .iter()
        .map(|dir| {
            kubm::plan::reactive::ReactivePolicy::load(dir)
                .with_context(|| format!("--reactive {}", dir.display()))
        })
        .collect::<Result<_>>()?;
    let reactive_sources = reactive
        .iter()
        .zip(&a.reactive)
        .map(|(policy, dir)| {
            kubm::eval::reactive_plan::ReactivePlans::new(policy, &planner).with_context(|| {
                format!(
                    "--reactive {}: {} joints and {} features, --model {} has {} and {}",
                    dir.display(),
                    policy.meta.d_q,
                    policy.meta.d_feat,
                    a.model.display(),
                    planner.d_q,
                    planner.d_feat
                )
            })
        })
        .collect::<Result<Vec<_>>>()?;
    // Policies without a monitor: no triggers to score.
    let mut unmonitored = Vec::new();
    let reactive_names: Vec<String> = reactive
        .iter()
        .map(|p| format!("reactive C={}", p.chunk()))
        .collect();
    for (source, name) in reactive_sources.iter().zip(&reactive_names) {
        policies.push((name, source, source.monitor_config(&monitor)));
        unmonitored.push(name.as_str());
    }
    // Every input is loaded: the folder now, removed again if nothing is written.
    let _out = super::common::OutputDir::create(&a.out, "--out")?;
    if a.expert {
        let rec = kubm::bridge::record::RecordConfig {
            endpoint: a.endpoint.clone(),
            token: a.token.clone(),
            tls: None,
            episodes: a.episodes as usize,
            seed: a.seed,
            test_fraction: 0.0,
            perturbations: a.perturb.clone(),
            task: None,
            heartbeat_secs: 0.1,
            silence_secs: 5.0,
            max_ticks: a.max_ticks,
        };
        let runs = rt
            .block_on(expert_runs(&rec, |i, r| say("expert", i, r.success, 0)))
            .with_context(|| format!("the bridge's expert at {}", a.endpoint))?;
        scores.push(score_runs("expert", &task, &scenario, kind, &runs));
    }
    let mut refusals = serde_json::Map::new();
    let mut notes = String::new();
    for (name, source, cfg) in policies {
        let runs = rt
            .block_on(run_episodes(
                source,
                &template(cfg),
                a.episodes as usize,
                a.seed,
                &a.perturb,
                |i, r| {
                    let triggers = r.run.trace.as_ref().map_or(0, |t| t.trigger_steps().len());
                    say(name, i, r.run.success, triggers);
                },
            ))
            .with_context(|| format!("{name} through {}", a.endpoint))?;
        let refused: Vec<_> = runs
            .iter()
            .filter_map(|r| r.refused.as_ref().map(|why| (r.run.index, why.clone())))
            .collect();
        if let Some((_, why)) = refused.first() {
            notes.push_str(&format!(
                "\n{} of {} episodes of {name} never ran (counted as failures): {why}\n",
                refused.len(),
                a.episodes
            ));
        }
        refusals.insert(
            name.to_string(),
            serde_json::json!({
                "refusals": runs.iter().filter_map(|r| r.report.as_ref()).map(|r| r.refusals.len()).sum::<usize>(),
                "local_clamps": runs.iter().filter_map(|r| r.report.as_ref()).map(|r| r.local_clamps).sum::<usize>(),
                "episodes_refused": refused,
            }),
        );
        let plain: Vec<_> = runs
            .into_iter()
            .map(|r| kubm::eval::closed_loop::EpisodeRun {
                trace: r.run.trace.filter(|_| !unmonitored.contains(&name)),
                ..r.run
            })
            .collect();
        scores.push(score_runs(name, &task, &scenario, kind, &plain));
    }
    let md = format!(
        "# Closed-loop evaluation through a bridge\n\n{} episodes per policy through {}; scenes from seed {}; scenario {scenario}; detection window {} steps.\n\n{}",
        a.episodes,
        a.endpoint,
        a.seed,
        kubm::eval::closed_loop::DETECTION_WINDOW,
        kubm::eval::report::scores_markdown(&scores)
    ) + &notes;
    write_text(&a.out.join("report.md"), &md)?;
    write_text(
        &a.out.join("scores.csv"),
        &kubm::eval::report::scores_csv(&scores),
    )?;
    let run = serde_json::json!({
        "kubm_version": env!("CARGO_PKG_VERSION"),
        "command": command_line(),
        "endpoint": a.endpoint,
        "model": a.model.display().to_string(),
        "seed": a.seed,
        "episodes": a.episodes,
        "scenario": scenario,
        "monitor": monitor,
        "monitor_toml": monitor_toml.as_ref().map(|p| p.display().to_string()),
        "refusals": refusals,
        "scores": scores,
        "secs": started.elapsed().as_secs_f64(),
    });
    write_text(
        &a.out.join("run.json"),
        &serde_json::to_string_pretty(&run)?,
    )?;
    if !quiet {
        outln!("{md}")?;
        outln!(
            "wrote report.md, scores.csv and run.json to {} in {:.1} s",
            a.out.display(),
            started.elapsed().as_secs_f64()
        )?;
    }
    Ok(())
}

/// How `kubm bridge eval` and `kubm tune --bridge` stream a model to a
/// bridge that resets: the model's joints and task, the monitor, the safety
/// rules (clamped or refused), a heartbeat every 0.1 s.
fn stream_template(
    endpoint: &str,
    token: &str,
    meta: &kubm::model::ModelMeta,
    monitor: MonitorConfig,
    clamp: bool,
    max_ticks: u64,
) -> StreamConfig {
    StreamConfig {
        endpoint: endpoint.to_string(),
        token: token.to_string(),
        joint_names: meta.joint_names.clone(),
        task: meta.task.clone(),
        monitor,
        safety: safety_for(clamp),
        heartbeat_secs: 0.1,
        silence_secs: 5.0,
        max_ticks,
        tls: None,
        clear_stop: false,
        max_first_step: None,
        max_plan_steps: None,
        reset: None,
    }
}

/// The scenario a list of perturbations makes, as scored and named.
fn scenario_of(
    perturb: &[kubm::bridge::proto::Perturbation],
) -> (kubm::eval::closed_loop::ScenarioKind, String) {
    use kubm::eval::closed_loop::ScenarioKind;
    match perturb.first() {
        None => (ScenarioKind::Nominal, "nominal".to_string()),
        Some(p) => {
            let blackout = p.kind == kubm::bridge::proto::perturbation::Kind::Blackout as i32;
            let names: Vec<String> = perturb.iter().map(perturbation_name).collect();
            let kind = if blackout {
                ScenarioKind::Blackout
            } else {
                ScenarioKind::Perturb
            };
            (kind, names.join("+"))
        }
    }
}

/// `kubm tune`'s closed-loop episodes through a bridge that resets (a
/// simulator behind the protocol): the same client, scenes and scoring as
/// `kubm bridge eval`, so a rule tuned here is measured the way eval will
/// measure it.
pub(super) struct BridgeEpisodes {
    rt: tokio::runtime::Runtime,
    template: StreamConfig,
    endpoint: String,
    episodes: usize,
    seed: u64,
    perturb: Vec<kubm::bridge::proto::Perturbation>,
}

impl BridgeEpisodes {
    /// Episodes `seed..seed + episodes` of the bridge at `endpoint`, the
    /// perturbed ones with `perturb`.
    pub(super) fn new(
        endpoint: &str,
        token: &str,
        meta: &kubm::model::ModelMeta,
        clamp: bool,
        episodes: usize,
        seed: u64,
        perturb: Vec<kubm::bridge::proto::Perturbation>,
    ) -> Result<Self> {
        if endpoint.starts_with("https://") {
            bail!(
                "--bridge {endpoint}: tuning speaks plain gRPC on a trusted link (loopback), as `kubm bridge eval` does"
            );
        }
        Ok(Self {
            rt: runtime()?,
            template: stream_template(
                endpoint,
                token,
                meta,
                MonitorConfig::default(),
                clamp,
                MAX_EPISODE_TICKS.into(),
            ),
            endpoint: endpoint.to_string(),
            episodes,
            seed,
            perturb,
        })
    }

    /// Scenes per scenario.
    pub(super) fn episodes(&self) -> usize {
        self.episodes
    }

    /// What the bridge does to the perturbed (or nominal) scenes.
    fn perturbations(&self, perturbed: bool) -> &[kubm::bridge::proto::Perturbation] {
        if perturbed { &self.perturb } else { &[] }
    }

    /// The perturbation's name (`object@30`).
    pub(super) fn perturbation(&self) -> String {
        scenario_of(&self.perturb).1
    }

    /// The episodes of one scenario run under `monitor` (plans as long as the
    /// bridge's episode); an episode whose first plan the bridge refuses is
    /// a failure with no steps, as in `kubm bridge eval`.
    pub(super) fn run(
        &self,
        source: &dyn kubm::monitor::PlanSource,
        monitor: &MonitorConfig,
        perturbed: bool,
        mut progress: impl FnMut(usize),
    ) -> Result<Vec<kubm::eval::closed_loop::EpisodeRun>> {
        let template = StreamConfig {
            monitor: MonitorConfig {
                horizon: MAX_EPISODE_TICKS as usize,
                ..monitor.clone()
            },
            ..self.template.clone()
        };
        let runs = self
            .rt
            .block_on(kubm::bridge::eval::run_episodes(
                source,
                &template,
                self.episodes,
                self.seed,
                self.perturbations(perturbed),
                |i, _| progress(i + 1),
            ))
            .with_context(|| format!("tuning through {}", self.endpoint))?;
        // Some refused episodes are failures, as in eval; all of them leave
        // nothing to tune on.
        let all_refused = runs.iter().all(|r| r.refused.is_some());
        if let Some(why) = runs
            .first()
            .and_then(|r| r.refused.as_deref())
            .filter(|_| all_refused)
        {
            bail!(
                "tuning through {}: the first plan of every episode was refused ({why}); \
                 --clamp clamps plans into the limits before sending",
                self.endpoint
            );
        }
        Ok(runs.into_iter().map(|r| r.run).collect())
    }

    /// [`Self::run`] scored as `kubm bridge eval` scores it.
    pub(super) fn score(
        &self,
        source: &dyn kubm::monitor::PlanSource,
        monitor: &MonitorConfig,
        perturbed: bool,
    ) -> Result<kubm::eval::closed_loop::PolicyScore> {
        let runs = self.run(source, monitor, perturbed, |_| {})?;
        let (kind, scenario) = scenario_of(self.perturbations(perturbed));
        Ok(kubm::eval::closed_loop::score_runs(
            "kubm + replan",
            &self.template.task,
            &scenario,
            kind,
            &runs,
        ))
    }
}

/// `object@60`, `blackout@30+10`.
fn perturbation_name(p: &kubm::bridge::proto::Perturbation) -> String {
    use kubm::bridge::proto::perturbation::Kind;
    let kind = match Kind::try_from(p.kind) {
        Ok(Kind::Object) => "object",
        Ok(Kind::Goal) => "goal",
        Ok(Kind::Blackout) => "blackout",
        _ => "unknown",
    };
    match p.duration_ticks {
        0 => format!("{kind}@{}", p.tick),
        d => format!("{kind}@{}+{d}", p.tick),
    }
}

fn stream_cmd(a: StreamArgs, quiet: bool) -> Result<()> {
    let loaded = kubm::model::load_model(&a.model)?;
    let planner = Planner::from_model(&loaded)?;
    let (base, monitor_toml) = super::common::model_monitor(&a.model, loaded.meta.d_q)?;
    let monitor = super::common::monitor_settings(base, a.threshold, None, loaded.meta.d_q)?;
    if !quiet {
        eprintln!("{}", super::common::monitor_origin(monitor_toml.as_deref()));
    }
    let tls = client_tls(&a.endpoint, a.tls_ca.as_deref(), a.tls_domain.as_ref())?;
    let cfg = StreamConfig {
        tls,
        clear_stop: a.clear_stop,
        endpoint: a.endpoint.clone(),
        token: a.token.clone(),
        joint_names: loaded.meta.joint_names.clone(),
        task: loaded.meta.task.clone(),
        monitor,
        safety: safety_for(a.clamp),
        heartbeat_secs: 0.1,
        silence_secs: 2.0,
        max_ticks: a.max_ticks,
        max_first_step: a.max_first_step,
        max_plan_steps: a.horizon.map(|h| h as usize),
        reset: a.reset_seed.map(|seed| kubm::bridge::proto::Reset {
            seed,
            expert: false,
            perturbations: a.perturb.clone(),
        }),
    };
    let sink = match (&a.save_rrd, a.rerun) {
        (Some(path), _) => Some(rerun_log::Sink::File(path)),
        (None, true) => Some(rerun_log::Sink::Viewer),
        (None, false) => None,
    };
    let mut live = LiveLog {
        rec: sink
            .as_ref()
            .map(|s| rerun_log::open("kubm_bridge", s))
            .transpose()?,
        failed: None,
        dt_secs: loaded.meta.dt_secs,
    };
    let streamed = runtime()?.block_on(async {
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                let _ = stop_tx.send(true);
            }
        });
        stream(&planner, &cfg, stop_rx, &mut |e| live.observe(&planner, e)).await
    });
    let report = match streamed {
        Ok(report) => report,
        // The bridge went away: keep what was recorded, then fail.
        Err(BridgeError::Lost { error, partial }) => {
            if let Some(path) = a.record.as_ref().filter(|_| !partial.episode.is_empty()) {
                write_record(path, &a, &cfg, monitor_toml.as_deref(), &partial)?;
                bail!(
                    "{error}; the {} steps recorded until then are in {}",
                    partial.episode.len(),
                    path.display()
                );
            }
            bail!("{error}");
        }
        Err(e) if is_stopped(&e) => {
            bail!("{e}; once it is safe for the robot to move, stream with --clear-stop")
        }
        Err(e) => return Err(e.into()),
    };
    if let Some(e) = live.failed.take() {
        eprintln!("warning: Rerun logging stopped: {e:#}");
    }
    if let Some(rec) = live.rec.take() {
        rec.flush_blocking()
            .map_err(|e| anyhow::anyhow!("flushing the Rerun stream: {e}"))?;
    }
    let replans = report.trace.as_ref().map_or(0, |t| t.replans.len());
    let replan_latency: Vec<f64> = report
        .plan_latency_secs
        .iter()
        .filter(|(id, _)| *id != 0)
        .map(|&(_, s)| s)
        .collect();
    if let Some(path) = &a.record {
        write_record(path, &a, &cfg, monitor_toml.as_deref(), &report)?;
    }
    if !quiet {
        for r in &report.refusals {
            outln!("refused plan {} ({}): {}", r.plan_id, r.rule, r.reason)?;
        }
        for (tick, why) in &report.holds {
            outln!("tick {tick}: {why}")?;
        }
        let ms = |v: Option<f64>| v.map_or("-".to_string(), |s| format!("{:.1}", s * 1e3));
        outln!(
            "heartbeat round trip: p50 {} ms, p99 {} ms ({} acks); replan to executing: median {} ms, max {} ms",
            ms(quantile(&report.heartbeat_rtt_secs, 0.5)),
            ms(quantile(&report.heartbeat_rtt_secs, 0.99)),
            report.heartbeat_rtt_secs.len(),
            ms(quantile(&replan_latency, 0.5)),
            ms(quantile(&replan_latency, 1.0)),
        )?;
        outln!(
            "{} ticks: task {}, {} plans sent ({replans} replans), {} refusals, {} clamps; {}{}",
            report.episode.len(),
            if report.episode.meta.success {
                "succeeded"
            } else {
                "not done"
            },
            report.plans_sent.len(),
            report.refusals.len(),
            report.clamps.len(),
            report.end,
            a.record
                .as_ref()
                .map(|p| format!("; recorded {}", p.display()))
                .unwrap_or_default()
        )?;
    }
    if !report.end.is_clean() {
        bail!("{}; the session ended with the robot held", report.end);
    }
    if matches!(report.end, SessionEnd::Interrupted { .. }) {
        bail!("interrupted: {}", report.end);
    }
    Ok(())
}

/// The bridge was stopped (latched) when the session began.
fn is_stopped(e: &BridgeError) -> bool {
    match e {
        BridgeError::Stopped(_) => true,
        BridgeError::Refused { rule, .. } => rule == "stopped",
        _ => false,
    }
}

/// Writes what a session did as a recording `kubm view` opens: the episode,
/// and the bridge log (plans, latencies, replans, refusals, clamps, holds, how
/// it ended) in its metadata.
fn write_record(
    path: &std::path::Path,
    a: &StreamArgs,
    cfg: &StreamConfig,
    monitor_toml: Option<&std::path::Path>,
    report: &StreamReport,
) -> Result<()> {
    let log = serde_json::json!({
        "endpoint": a.endpoint,
        "model": a.model.display().to_string(),
        "monitor": cfg.monitor,
        "monitor_toml": monitor_toml.map(|p| p.display().to_string()),
        "end": report.end.to_string(),
        "plans_sent": report.plans_sent,
        "plan_latency_secs": report.plan_latency_secs,
        "heartbeat_rtt_secs": report.heartbeat_rtt_secs,
        "replans": report.trace.as_ref().map(|t| &t.replans),
        "refusals": report.refusals.iter().map(|r| serde_json::json!({
            "plan_id": r.plan_id, "sequence": r.sequence, "rule": r.rule, "reason": r.reason,
        })).collect::<Vec<_>>(),
        "clamps": report.clamps.iter().map(|c| serde_json::json!({
            "plan_id": c.plan_id, "step": c.step, "joint": c.joint, "rule": c.rule,
            "requested": c.requested, "applied": c.applied,
        })).collect::<Vec<_>>(),
        "holds": report.holds,
    });
    let info = std::collections::BTreeMap::from([
        ("bridge_log".to_string(), log.to_string()),
        ("command".to_string(), command_line()),
    ]);
    kubm::recording::write_recording(
        path,
        std::slice::from_ref(&report.episode),
        &kubm::recording::TopicMap::default(),
        &info,
    )?;
    Ok(())
}

/// The session in Rerun as it runs: each step as it arrives (tracked and
/// predicted points, monitor error, joints), and plans sent, refusals and
/// holds as events. A logging failure stops the logging, not the session.
struct LiveLog {
    rec: Option<rerun::RecordingStream>,
    failed: Option<anyhow::Error>,
    /// The robot's control period, from the steps seen.
    dt_secs: f64,
}

impl LiveLog {
    fn observe(&mut self, planner: &Planner, event: StreamEvent<'_>) {
        let Some(rec) = &self.rec else { return };
        if let StreamEvent::Step { episode, .. } = &event {
            self.dt_secs = episode.meta.dt_secs;
        }
        if let Err(e) = Self::log(rec, planner, self.dt_secs, event) {
            self.failed = Some(e);
            self.rec = None;
        }
    }

    fn log(
        rec: &rerun::RecordingStream,
        planner: &Planner,
        dt_secs: f64,
        event: StreamEvent<'_>,
    ) -> Result<()> {
        let text = |level, msg: String| -> Result<()> {
            rec.log("events", &rerun::TextLog::new(msg).with_level(level))?;
            Ok(())
        };
        match event {
            StreamEvent::Step {
                episode,
                trace,
                monitored,
                status,
                points_px,
                visible,
            } => {
                let t = episode.len().saturating_sub(1);
                if t == 0 {
                    let names: Vec<String> =
                        episode.meta.joints.iter().map(|j| j.name.clone()).collect();
                    // Live: no error known yet (the legend goes top left).
                    rerun_log::log_layout(rec, &names, &[], f64::NAN)?;
                }
                let monitor = trace
                    .filter(|_| monitored)
                    .and_then(|tr| tr.steps.last().map(|ts| (tr, ts)));
                rerun_log::log_step(rec, planner, episode, t, monitor)?;
                rerun_log::log_tracked(rec, points_px, visible)?;
                rec.log(
                    "bridge/mode",
                    &rerun::Scalars::single(f64::from(status.mode)),
                )?;
            }
            StreamEvent::PlanSent {
                plan_id,
                sequence,
                tick,
            } => text(
                rerun::TextLogLevel::INFO,
                format!("tick {tick}: plan {plan_id} sent (sequence {sequence})"),
            )?,
            StreamEvent::Refused(r) => text(
                rerun::TextLogLevel::WARN,
                format!("plan {} refused ({}): {}", r.plan_id, r.rule, r.reason),
            )?,
            StreamEvent::Held { tick, reason } => {
                text(rerun::TextLogLevel::WARN, format!("tick {tick}: {reason}"))?
            }
            // The frame follows its step's status: logged at that step.
            StreamEvent::Frame { step, frame } => {
                rec.set_time_sequence("step", step as i64);
                rec.set_duration_secs("time", step as f64 * dt_secs);
                rerun_log::log_frame(rec, frame)?;
            }
        }
        Ok(())
    }
}

/// A finite number above 0.
fn parse_positive(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("{s}: expected a finite number above 0")),
    }
}

/// A number from 0 to 1.
fn parse_fraction(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        _ => Err(format!("{s}: expected a number from 0 to 1")),
    }
}

/// KIND@TICK or blackout@TICK+TICKS.
pub(super) fn parse_perturbation(s: &str) -> Result<kubm::bridge::proto::Perturbation, String> {
    use kubm::bridge::proto::perturbation::Kind;
    let err = || format!("{s}: expected KIND@TICK (object@40, goal@60) or blackout@TICK+TICKS");
    let (kind, at) = s.split_once('@').ok_or_else(err)?;
    let (tick, duration) = match at.split_once('+') {
        Some((t, d)) => (t, Some(d)),
        None => (at, None),
    };
    let tick: u64 = tick.parse().map_err(|_| err())?;
    if tick == 0 {
        return Err(format!("{s}: ticks count from 1"));
    }
    let duration_ticks: u64 = duration
        .map(str::parse)
        .transpose()
        .map_err(|_| err())?
        .unwrap_or(0);
    let kind = match kind {
        "object" => Kind::Object,
        "goal" => Kind::Goal,
        "blackout" => Kind::Blackout,
        _ => return Err(err()),
    };
    if duration.is_some() && kind != Kind::Blackout {
        return Err(format!("{s}: only a blackout lasts (+TICKS)"));
    }
    Ok(kubm::bridge::proto::Perturbation {
        kind: kind as i32,
        tick,
        duration_ticks,
    })
}

/// The safety rules with the clamp policy, or the refuse policy.
fn safety_for(clamp: bool) -> SafetyConfig {
    SafetyConfig {
        policy: if clamp {
            ViolationPolicy::Clamp
        } else {
            ViolationPolicy::Refuse
        },
        ..SafetyConfig::default()
    }
}

/// TLS to the bridge: with an `https://` endpoint, the CA to trust (required).
fn client_tls(
    endpoint: &str,
    tls_ca: Option<&std::path::Path>,
    tls_domain: Option<&String>,
) -> Result<Option<ClientTls>> {
    let https = endpoint.starts_with("https://");
    Ok(match tls_ca {
        Some(ca) if https => Some(ClientTls {
            ca_pem: read_pem("--tls-ca", ca)?,
            domain: tls_domain.cloned(),
        }),
        Some(_) => bail!("--tls-ca: the endpoint {endpoint} is not https://"),
        None if https => bail!(
            "--endpoint {endpoint}: pass --tls-ca FILE (the CA that signed the bridge's certificate)"
        ),
        None => None,
    })
}

//! The services built into `apf` (`apf service NAME ARGS...`), so `apf up` can start each
//! process of the set from this one binary. Each service is also its own binary
//! (`apf-sim`, `apf-sensing`, `apf-inference`, `apf-control`, `apf-logger`, and with the
//! `mujoco` feature `apf-sim-mujoco`, and `apf-bridge`).

use anyhow::{Context as _, bail};

/// Names of the built-in services.
pub const NAMES: &[&str] = &[
    "sim",
    #[cfg(feature = "mujoco")]
    "sim-mujoco",
    "sensing",
    "inference",
    "control",
    "logger",
    #[cfg(feature = "bridge")]
    "bridge",
];

/// Checks the config files the set's built-in services will load (`apf:control`'s and
/// `apf:inference`'s `--config`, with the robot profile of `--profile`: control's config with
/// the profile's keys, the policy's contract against the profile), so a bad value or a policy
/// the robot refuses is reported, naming its file and key, before any child starts. `args`
/// are a process's arguments after substitution.
pub fn check_config(service: &str, args: &[String]) -> anyhow::Result<()> {
    let value_of = |flag: &str| {
        let eq = format!("{flag}=");
        args.iter().enumerate().find_map(|(i, a)| {
            if a == flag {
                args.get(i + 1).map(std::path::PathBuf::from)
            } else {
                a.strip_prefix(&eq).map(std::path::PathBuf::from)
            }
        })
    };
    let config = value_of("--config");
    let profile = value_of("--profile")
        .map(|p| robots::RobotProfile::load(&p))
        .transpose()?;
    match service {
        // Control's own start-time check: its files, and a robot that would stand up
        // without an operator (`auto_enable`/`auto_recover` on a robot's profile).
        "control" => control::check_args(args)?,
        "inference" => {
            // Its command line as the service parses it (an engine this build leaves out).
            inference::check_args(args)?;
            if let Some(path) = &config {
                // Its torque-aware clamp on this robot (a limit above the profile's, or none
                // at all without a profile, is refused).
                let loaded = inference::PolicyConfig::load(path)?.for_robot(profile.as_ref())?;
                if let Err((key, reason)) = loaded.config.torque_limit() {
                    anyhow::bail!("policy config {}: key '{key}': {reason}", path.display());
                }
                if let Some(p) = &profile {
                    // The check the inference service makes at start, so `apf up` refuses
                    // what inference would.
                    inference::check_contract(&loaded.config, p)
                        .with_context(|| format!("policy config {}", path.display()))?;
                }
            }
        }
        #[cfg(feature = "bridge")]
        "bridge" => {
            let argv = std::iter::once("apf-bridge".to_string()).chain(args.iter().cloned());
            bridge::check_args(&<bridge::Args as clap::Parser>::try_parse_from(argv)?)?;
        }
        _ => {}
    }
    Ok(())
}

/// Runs service `name` with `args` (without a program name) in this process.
pub fn run(name: &str, args: Vec<String>) -> anyhow::Result<()> {
    let argv = std::iter::once(format!("apf-{name}")).chain(args).collect();
    match name {
        "sim" => sim::main_from_args(argv),
        #[cfg(feature = "mujoco")]
        "sim-mujoco" => sim_mujoco::main_from_args(argv),
        #[cfg(not(feature = "mujoco"))]
        "sim-mujoco" => bail!(
            "this apf was built without the `mujoco` feature: build it with `--features mujoco` (tools/scripts/setup.sh installs MuJoCo)"
        ),
        "sensing" => sensing::main_from_args(argv),
        "inference" => inference::main_from_args(argv),
        "control" => control::main_from_args(argv),
        "logger" => logger::main_from_args(argv),
        #[cfg(feature = "bridge")]
        "bridge" => bridge::main_from_args(argv),
        #[cfg(not(feature = "bridge"))]
        "bridge" => bail!(
            "this apf was built without the `bridge` feature: build it with `--features bridge`"
        ),
        other => bail!(
            "unknown service `{other}`; built-in services: {}",
            NAMES.join(", ")
        ),
    }
}

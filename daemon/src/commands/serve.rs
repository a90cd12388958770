//! `hilare serve`.

use crate::cli::ServeCmd;
use crate::serve::config::{ServeConfig, ServeFlags};
use crate::serve::StopSignal;

pub(super) fn run(cmd: ServeCmd) -> anyhow::Result<()> {
    super::init_tracing();
    let flags = ServeFlags {
        config: cmd.config,
        listen: cmd.listen,
        log_dir: cmd.log_dir,
        log_formats: cmd.log_format,
        robots: cmd.robots,
        emulated: cmd.emulated,
        emulated_prefix: cmd.emulated_prefix,
        token_file: cmd.token_file,
        env_token: std::env::var("HILARE_TOKEN").ok(),
        foxglove: cmd.foxglove,
        no_foxglove: cmd.no_foxglove,
        time_scale: Some(cmd.time_scale),
        zenoh: crate::serve::bus_settings::ZenohFlags {
            enabled: cmd.zenoh,
            fleet: cmd.fleet,
            insecure: cmd.zenoh_insecure,
            connect: cmd.zenoh_connect,
            listen: cmd.zenoh_listen,
            name: cmd.zenoh_name,
            no_multicast: cmd.zenoh_no_multicast,
        },
        ros2: crate::serve::ros2_settings::Ros2Flags {
            enabled: cmd.ros2 || cmd.ros2_domain_id.is_some() || cmd.ros2_commands,
            domain_id: cmd.ros2_domain_id,
            commands: cmd.ros2_commands,
            env: crate::serve::ros2_settings::Ros2Flags::process_env(),
        },
    };
    let runtime = super::runtime()?;
    let served = runtime.block_on(async move {
        // SIGINT and SIGTERM are the daemon's from here on, through every stage of start-up.
        let stop = StopSignal::catch()?;
        // Reading a file can block for ever (a FIFO no one writes): off the runtime.
        let cfg = stop
            .during_blocking("reading the configuration", move || {
                ServeConfig::resolve(&flags)
            })
            .await?;
        crate::serve::run(cfg, stop).await
    });
    // A read left blocked by a stop must not hold the exit.
    runtime.shutdown_timeout(std::time::Duration::from_millis(200));
    served
}

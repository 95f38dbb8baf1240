//! `seatrack mcu-sim`: the simulated MCU on a pseudo-terminal, or the closed loop in
//! virtual time, as a command-line tool.

use crate::robot::{closed_loop, sim};

/// `seatrack mcu-sim`: the simulated MCU and robot.
#[derive(Debug, clap::Args)]
pub struct McuSimArgs {
    /// Serve the MCU protocol on a pseudo-terminal and print its device path (runs until Ctrl-C)
    #[arg(long, conflicts_with = "closed_loop")]
    pub pty: bool,
    /// Run the closed-loop scenario (camera, controller, MCU) in virtual time and print the centring figure
    #[arg(long)]
    pub closed_loop: bool,
    /// Watchdog: stop all actuators after this long without a valid frame, milliseconds
    #[arg(long, default_value_t = 500, value_name = "MS")]
    pub watchdog_ms: u64,
    /// Length of the closed-loop scenario, seconds of virtual time
    #[arg(long, default_value_t = 60, value_name = "S")]
    pub seconds: u64,
    /// Inject a fault, KIND[=ARG][@START][+DURATION], repeatable: silent (send nothing),
    /// reboot, refuse=idle|land|water (Nack refused), flag=NAME[,NAME] (report fault bits:
    /// servo, jet_1..jet_4, undervoltage, overcurrent, bit<N>). Times from the simulator's
    /// start, e.g. --fault silent@5s+8s --fault reboot@20s --fault refuse=water@30s+3s
    #[arg(long = "fault", value_name = "FAULT")]
    pub faults: Vec<sim::ScheduledFault>,
}

/// Runs `seatrack mcu-sim`.
pub async fn run(args: McuSimArgs) -> anyhow::Result<()> {
    let config = sim::SimConfig {
        watchdog: std::time::Duration::from_millis(args.watchdog_ms),
        schedule: args.faults.clone(),
        ..sim::SimConfig::default()
    };
    if args.closed_loop {
        let scenario = closed_loop::Scenario {
            duration: std::time::Duration::from_secs(args.seconds),
            sim: config,
            ..closed_loop::Scenario::default()
        };
        let report = closed_loop::run(&scenario);
        println!("{report:#?}");
        println!(
            "closed loop: target centred (+/-10 % of image width) in {:.1} % of {} frames after acquisition",
            report.centred_fraction() * 100.0,
            report.frames_after_acquisition
        );
        return Ok(());
    }
    anyhow::ensure!(
        args.pty,
        "choose --pty (serve the MCU protocol) or --closed-loop (run the scenario)"
    );
    let cancel = crate::robot::CancellationToken::new();
    let on_signal = cancel.clone();
    tokio::spawn(async move {
        // An error installing the handler leaves the process to be killed instead.
        let _ = tokio::signal::ctrl_c().await;
        on_signal.cancel();
    });
    let last = sim::serve_pty(config, cancel, |device| {
        println!("{}", device.display());
        println!("mcu-sim: serving the MCU protocol on {0}; point the edge at it with mcu = \"serial:{0}\". Ctrl-C stops.", device.display());
        for fault in &args.faults {
            println!("mcu-sim: fault {fault:?}");
        }
    })
    .await?;
    println!(
        "mcu-sim: stopped. frames {} (drives {}, discarded in idle {}, heartbeats {}, bad {}), reboots {}, watchdog trips {}, final pose x {:.2} m y {:.2} m heading {:.0} deg",
        last.counters.frames,
        last.counters.drives,
        last.counters.drives_discarded,
        last.counters.heartbeats,
        last.counters.bad_frames,
        last.counters.reboots,
        last.telemetry.watchdog_trips,
        last.pose.x_m,
        last.pose.y_m,
        last.pose.heading_rad.to_degrees()
    );
    Ok(())
}

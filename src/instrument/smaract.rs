//! The SmarAct MCS driver: open-loop stepping over TCP with the ASCII programming interface
//! (synchronous mode), as the device layer's [`Actuator`] on a wall [`Clock`] (so a
//! [`crate::device::Positioner`]), plus one-burst and controller-status calls of its own.
//!
//! Mapping of the paper's sawtooth input (a, f, d, T_h) to one `:MST` burst: amplitude code =
//! round(a · `amplitude_units_per_v`), frequency = round(f) Hz, steps = max(1, round(f·T_h))
//! with the sign of d times the axis' `direction_sign`; the controller executes whole periods,
//! so the burst ends — and the axis stops — at a period boundary, |steps|/f after it started.
//!
//! Invariants: one command in flight, one reply per command; after a timeout, a closed link or a
//! reply out of sequence the link is dropped (a late reply can never be taken for the answer to a
//! later command); every error path sends a stop to every configured channel (reconnecting if
//! needed) before the error is returned; a (re)connection first stops every configured channel;
//! dropping the driver stops every channel. A drive held through [`Actuator::set_drive`] is a
//! sequence of bursts of `burst_s`, renewed only while [`Clock::advance`] waits, so a host that
//! stops calling (crash, hang) leaves the axes moving for at most one burst. The driver has no
//! truth: [`Actuator::status`] reports what it commanded, [`SmaractStage::controller_status`]
//! what the controller says.

use super::config::SmaractConfig;
use super::mcs::{self, ChannelStatus, Command, Reply};
use crate::axis::Axis;
use crate::device::{Actuator, AxisStatus, Clock, ClockKind, DeviceError};
use crate::plant::Drive;
use std::io::{BufRead, BufReader, ErrorKind, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

/// One `:MST` burst as sent to the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepCommand {
    pub channel: u32,
    /// Number of steps; the sign is the direction on the controller's channel.
    pub steps: i32,
    /// Amplitude code 0..=4095.
    pub amplitude: u32,
    pub frequency_hz: u32,
}

impl StepCommand {
    /// Duration of the burst [s] = |steps| / f.
    pub fn duration_s(&self) -> f64 {
        self.steps.unsigned_abs() as f64 / self.frequency_hz as f64
    }
    fn command(&self) -> Command {
        Command::MoveStep {
            channel: self.channel,
            steps: self.steps,
            amplitude: self.amplitude,
            frequency_hz: self.frequency_hz,
        }
    }
}

/// A raw connection to an MCS: sends commands, reads reply lines. No retries, no policy — the
/// driver builds those on top; tests use it to send what the driver would refuse to.
pub struct McsLink {
    device: String,
    timeout: Duration,
    writer: TcpStream,
    reader: BufReader<TcpStream>,
}

impl McsLink {
    /// Opens a TCP connection (connect and every reply bounded by `timeout`).
    pub fn open(address: &str, timeout: Duration) -> Result<McsLink, DeviceError> {
        let device = format!("smaract-mcs {address}");
        let gone = |reason: String| DeviceError::Disconnected {
            device: device.clone(),
            reason,
        };
        let addrs: Vec<_> = address
            .to_socket_addrs()
            .map_err(|e| gone(format!("cannot resolve {address}: {e}")))?
            .collect();
        let mut last = format!("{address} resolves to no address");
        for a in addrs {
            match TcpStream::connect_timeout(&a, timeout) {
                Ok(s) => {
                    let setup = s
                        .set_nodelay(true)
                        .and_then(|_| s.set_read_timeout(Some(timeout)))
                        .and_then(|_| s.set_write_timeout(Some(timeout)))
                        .and_then(|_| s.try_clone());
                    let reader = setup.map_err(|e| gone(format!("socket setup: {e}")))?;
                    return Ok(McsLink {
                        device,
                        timeout,
                        writer: s,
                        reader: BufReader::new(reader),
                    });
                }
                Err(e) => last = format!("connect to {a}: {e}"),
            }
        }
        Err(gone(last))
    }

    /// Sends `cmd` and reads one reply line. A timeout, a closed connection or a malformed line
    /// is an error; the caller must then drop the link.
    pub fn transact(&mut self, cmd: &Command) -> Result<Reply, DeviceError> {
        let wire = cmd.encode();
        let gone = |reason: String| DeviceError::Disconnected {
            device: self.device.clone(),
            reason,
        };
        self.writer
            .write_all(wire.as_bytes())
            .and_then(|_| self.writer.flush())
            .map_err(|e| gone(format!("sending `{cmd}`: {e}")))?;
        let mut buf = Vec::with_capacity(32);
        let read = (&mut self.reader)
            .take(mcs::MAX_LINE_BYTES as u64)
            .read_until(b'\n', &mut buf);
        match read {
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                Err(DeviceError::Timeout {
                    device: self.device.clone(),
                    command: cmd.to_string(),
                    timeout_ms: self.timeout.as_millis() as u64,
                })
            }
            Err(e) => Err(gone(format!("reading the reply to `{cmd}`: {e}"))),
            Ok(0) => Err(gone(format!(
                "the controller closed the connection (no reply to `{cmd}`)"
            ))),
            Ok(_) if buf.last() != Some(&b'\n') => {
                if buf.len() >= mcs::MAX_LINE_BYTES {
                    Err(self.protocol(cmd, &buf, "reply line longer than 256 bytes"))
                } else {
                    Err(gone(format!(
                        "the connection closed in the middle of the reply to `{cmd}`"
                    )))
                }
            }
            Ok(_) => {
                let line = String::from_utf8_lossy(&buf);
                Reply::parse(line.trim_end_matches('\n'))
                    .map_err(|why| self.protocol(cmd, &buf, &why))
            }
        }
    }

    fn protocol(&self, cmd: &Command, reply: &[u8], reason: &str) -> DeviceError {
        DeviceError::Protocol {
            device: self.device.clone(),
            command: cmd.to_string(),
            reply: String::from_utf8_lossy(reply).trim_end().to_string(),
            reason: reason.to_string(),
        }
    }
}

/// A drive held through [`Actuator::set_drive`]: renewed as bursts while [`Clock::advance`]
/// waits.
#[derive(Debug, Clone, Copy)]
struct Held {
    drive: Drive,
    renew_at_s: f64,
}

/// The last burst acknowledged on an axis and when the driver expects it to end.
#[derive(Debug, Clone, Copy)]
struct Sent {
    drive: Drive,
    end_s: f64,
}

/// The SmarAct MCS stage driver.
pub struct SmaractStage {
    cfg: SmaractConfig,
    device: String,
    address: String,
    link: Option<McsLink>,
    connections: u32,
    version: (u32, u32, u32),
    channels: u32,
    clock0: Instant,
    axes: Vec<Axis>,
    held: [Option<Held>; 3],
    sent: [Option<Sent>; 3],
    /// The last [`Self::ensure_link`] found the controller unreachable after the whole
    /// reconnect policy (the error path then does not run the policy a second time).
    unreachable: bool,
}

impl SmaractStage {
    /// Validates the configuration, connects (with the reconnect policy), sets synchronous
    /// mode, checks the channels against the controller and stops every configured channel.
    pub fn connect(cfg: SmaractConfig) -> Result<SmaractStage, DeviceError> {
        let address = cfg
            .socket_address()
            .and_then(|a| cfg.validate().map(|_| a))
            .map_err(|e| DeviceError::Disconnected {
                device: format!("smaract-mcs {}", cfg.address),
                reason: format!("invalid configuration: {e}"),
            })?;
        let mut stage = SmaractStage {
            device: format!("smaract-mcs {address}"),
            address,
            axes: cfg.axes.keys().copied().collect(),
            cfg,
            link: None,
            connections: 0,
            version: (0, 0, 0),
            channels: 0,
            clock0: Instant::now(),
            held: [None; 3],
            sent: [None; 3],
            unreachable: false,
        };
        stage.ensure_link()?;
        Ok(stage)
    }

    pub fn config(&self) -> &SmaractConfig {
        &self.cfg
    }
    /// Device name used in errors (`smaract-mcs host:port`).
    pub fn device(&self) -> &str {
        &self.device
    }
    /// Interface version reported by `:GIV` at the last connection.
    pub fn interface_version(&self) -> (u32, u32, u32) {
        self.version
    }
    /// Number of channels reported by `:GNC`.
    pub fn controller_channels(&self) -> u32 {
        self.channels
    }
    /// Successful reconnections after the first connection.
    pub fn reconnects(&self) -> u32 {
        self.connections.saturating_sub(1)
    }
    pub fn is_connected(&self) -> bool {
        self.link.is_some()
    }

    /// Drives `axis` with `drive` for `hold_s` seconds as one burst, rounded to whole sawtooth
    /// periods, after which the axis stops at a period boundary by itself (the paper's (a, f, d,
    /// T_h), no renewal). Forgets a drive held on that axis. Returns the burst sent.
    pub fn burst(
        &mut self,
        axis: Axis,
        drive: &Drive,
        hold_s: f64,
    ) -> Result<StepCommand, DeviceError> {
        self.held[axis.index()] = None;
        self.send_burst(axis, drive, hold_s)
    }

    /// The controller's status of `axis` (`:GS`); [`ChannelStatus::is_idle`] tells rest from
    /// motion.
    pub fn controller_status(&mut self, axis: Axis) -> Result<ChannelStatus, DeviceError> {
        let channel = self
            .channel_of(axis)
            .inspect_err(|_| self.stop_every_channel_quietly())?
            .channel;
        match self.command(&Command::GetStatus { channel })? {
            Reply::Status { code, .. } => Ok(ChannelStatus::from_code(code)),
            _ => unreachable!("reply_fits admits only a status"),
        }
    }

    /// The burst that drives `axis` with `drive` for `hold_s` (pure; validates the request).
    pub fn step_command(
        &self,
        axis: Axis,
        drive: &Drive,
        hold_s: f64,
    ) -> Result<StepCommand, DeviceError> {
        let ch = self.channel_of(axis)?;
        let range = |field: &'static str, value: f64, allowed: String| DeviceError::OutOfRange {
            device: self.device.clone(),
            field,
            value,
            allowed,
        };
        let f = drive.frequency_hz();
        if f < self.cfg.min_frequency_hz || f > self.cfg.max_frequency_hz {
            return Err(range(
                "frequency_hz",
                f,
                format!(
                    "{} to {} Hz",
                    self.cfg.min_frequency_hz, self.cfg.max_frequency_hz
                ),
            ));
        }
        let frequency_hz = (f.round() as u32).clamp(mcs::MIN_FREQUENCY_HZ, mcs::MAX_FREQUENCY_HZ);
        let code = (drive.amplitude_v() * self.cfg.amplitude_units_per_v).round();
        if code > mcs::MAX_AMPLITUDE_CODE as f64 {
            return Err(range(
                "amplitude_v",
                drive.amplitude_v(),
                format!("0 to {:.3} V", self.cfg.max_amplitude_v()),
            ));
        }
        if !(hold_s.is_finite() && hold_s > 0.0) {
            return Err(range("hold_s", hold_s, "greater than 0 s".into()));
        }
        let steps = (frequency_hz as f64 * hold_s).round().max(1.0);
        if steps > mcs::MAX_STEPS as f64 {
            return Err(range(
                "steps",
                steps,
                format!("1 to {} steps per burst (f·T_h)", mcs::MAX_STEPS),
            ));
        }
        let sign = drive.direction().sign() as i32 * ch.direction_sign;
        Ok(StepCommand {
            channel: ch.channel,
            steps: sign * steps as i32,
            amplitude: code as u32,
            frequency_hz,
        })
    }

    fn channel_of(&self, axis: Axis) -> Result<super::AxisChannel, DeviceError> {
        self.cfg
            .axes
            .get(&axis)
            .copied()
            .ok_or_else(|| DeviceError::NoSuchAxis {
                device: self.device.clone(),
                axis,
                configured: self
                    .axes
                    .iter()
                    .map(|a| a.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }

    /// Opens the link if it is down: up to 1 + `reconnect_attempts` tries with doubling backoff.
    fn ensure_link(&mut self) -> Result<(), DeviceError> {
        self.unreachable = false;
        if self.link.is_some() {
            return Ok(());
        }
        let mut last = None;
        for attempt in 0..=self.cfg.reconnect_attempts {
            if attempt > 0 {
                let ms = self
                    .cfg
                    .reconnect_backoff_ms
                    .saturating_mul(1 << (attempt - 1).min(16));
                std::thread::sleep(Duration::from_millis(ms));
            }
            match self.open_and_prepare() {
                Ok(link) => {
                    self.link = Some(link);
                    self.connections += 1;
                    if self.connections > 1 {
                        tracing::warn!("{}: reconnected; every channel stopped", self.device);
                    }
                    return Ok(());
                }
                Err(e) => last = Some(e),
            }
        }
        self.unreachable = true;
        Err(last.expect("at least one attempt"))
    }

    /// Connect, synchronous mode, version, channel count, stop every configured channel.
    fn open_and_prepare(&mut self) -> Result<McsLink, DeviceError> {
        let timeout = Duration::from_millis(self.cfg.timeout_ms);
        let mut link = McsLink::open(&self.address, timeout)?;
        self.held = [None; 3];
        self.sent = [None; 3];
        expect_ack(&mut link, &Command::SetCommunicationMode(0))?;
        let cmd = Command::GetInterfaceVersion;
        self.version = match link.transact(&cmd)? {
            Reply::InterfaceVersion(a, b, c) => (a, b, c),
            r => return Err(unexpected(&link, &cmd, r)),
        };
        let cmd = Command::GetNumberOfChannels;
        self.channels = match link.transact(&cmd)? {
            Reply::NumberOfChannels(n) => n,
            r => return Err(unexpected(&link, &cmd, r)),
        };
        for (axis, ch) in &self.cfg.axes {
            if ch.channel >= self.channels {
                return Err(DeviceError::OutOfRange {
                    device: self.device.clone(),
                    field: "channel",
                    value: ch.channel as f64,
                    allowed: format!(
                        "0 to {} (axis {axis}; the controller has {} channels)",
                        self.channels.saturating_sub(1),
                        self.channels
                    ),
                });
            }
        }
        for ch in self.cfg.axes.values() {
            expect_ack(
                &mut link,
                &Command::Stop {
                    channel: ch.channel,
                },
            )?;
        }
        Ok(link)
    }

    /// One command on the (re)opened link; a link-level failure drops the link.
    fn request(&mut self, cmd: &Command) -> Result<Reply, DeviceError> {
        self.ensure_link()?;
        let link = self.link.as_mut().expect("ensured");
        let result = link.transact(cmd);
        let result = match result {
            Ok(Reply::Error { channel, code }) if code != 0 => Err(DeviceError::Controller {
                device: self.device.clone(),
                command: cmd.to_string(),
                channel,
                code,
                text: mcs::error_text(code).to_string(),
            }),
            Ok(r) if reply_fits(cmd, &r) => Ok(r),
            Ok(r) => Err(unexpected(link, cmd, r)),
            Err(e) => Err(e),
        };
        if matches!(
            result,
            Err(DeviceError::Timeout { .. }
                | DeviceError::Disconnected { .. }
                | DeviceError::Protocol { .. })
        ) {
            self.link = None;
        }
        result
    }

    /// [`Self::request`], and on any error a stop to every channel before returning it —
    /// unless the request found the controller unreachable after the whole reconnect policy:
    /// then nothing can reach a channel, and running the policy again would only delay the
    /// error (each failing call makes at most 1 + `reconnect_attempts` connection attempts).
    fn command(&mut self, cmd: &Command) -> Result<Reply, DeviceError> {
        self.request(cmd).inspect_err(|_| {
            if self.unreachable {
                self.held = [None; 3];
                tracing::error!(
                    "{}: unreachable; no stop could be sent (bursts end by themselves)",
                    self.device
                );
            } else {
                self.stop_every_channel_quietly()
            }
        })
    }

    fn stop_every_channel_quietly(&mut self) {
        if let Err(e) = self.stop_every_channel() {
            tracing::error!("{}: could not stop every channel: {e}", self.device);
        }
    }

    fn stop_every_channel(&mut self) -> Result<(), DeviceError> {
        self.held = [None; 3];
        for a in Axis::ALL {
            self.end_within_a_period(a);
        }
        let channels: Vec<u32> = self.cfg.axes.values().map(|c| c.channel).collect();
        let mut first = None;
        for channel in channels {
            if self.link.is_none() {
                // A (re)connection stops every configured channel itself; one run of the
                // reconnect policy for all of them.
                return match self.ensure_link() {
                    Ok(()) => Ok(()),
                    Err(e) => Err(first.unwrap_or(e)),
                };
            }
            if let Err(e) = self.request(&Command::Stop { channel }) {
                first.get_or_insert(e);
            }
        }
        if first.is_some() && self.link.is_none() && !self.unreachable {
            // The last channel's stop lost the link: a reconnection stops every channel,
            // including the one whose stop did not arrive.
            let _ = self.ensure_link();
        }
        first.map_or(Ok(()), Err)
    }

    fn send_burst(
        &mut self,
        axis: Axis,
        drive: &Drive,
        hold_s: f64,
    ) -> Result<StepCommand, DeviceError> {
        let burst = self
            .step_command(axis, drive, hold_s)
            .inspect_err(|_| self.stop_every_channel_quietly())?;
        self.command(&burst.command())?;
        // A running burst is replaced at its next period boundary: at most one period later.
        let now = self.now_s();
        let late = self.sent[axis.index()]
            .filter(|s| s.end_s > now)
            .map_or(0.0, |s| s.drive.period_s());
        self.sent[axis.index()] = Some(Sent {
            drive: *drive,
            end_s: now + late + burst.duration_s(),
        });
        Ok(burst)
    }

    /// After a stop the controller ends the period being executed.
    fn end_within_a_period(&mut self, axis: Axis) {
        let now = self.now_s();
        if let Some(s) = &mut self.sent[axis.index()] {
            s.end_s = s.end_s.min(now + s.drive.period_s());
        }
    }
}

fn reply_fits(cmd: &Command, r: &Reply) -> bool {
    match (cmd, r) {
        (Command::GetInterfaceVersion, Reply::InterfaceVersion(..)) => true,
        (Command::GetNumberOfChannels, Reply::NumberOfChannels(_)) => true,
        (Command::GetStatus { channel }, Reply::Status { channel: c, .. }) => *c == *channel as i64,
        (
            Command::SetCommunicationMode(_) | Command::MoveStep { .. } | Command::Stop { .. },
            Reply::Error { channel, code: 0 },
        ) => *channel == cmd.reply_channel(),
        _ => false,
    }
}

fn unexpected(link: &McsLink, cmd: &Command, r: Reply) -> DeviceError {
    link.protocol(
        cmd,
        r.encode().as_bytes(),
        "reply does not answer this command",
    )
}

fn expect_ack(link: &mut McsLink, cmd: &Command) -> Result<(), DeviceError> {
    match link.transact(cmd)? {
        Reply::Error { code, channel } if code != 0 => Err(DeviceError::Controller {
            device: link.device.clone(),
            command: cmd.to_string(),
            channel,
            code,
            text: mcs::error_text(code).to_string(),
        }),
        r if reply_fits(cmd, &r) => Ok(()),
        r => Err(unexpected(link, cmd, r)),
    }
}

impl Actuator for SmaractStage {
    fn axes(&self) -> &[Axis] {
        &self.axes
    }

    /// Sends a burst of `burst_s` and holds the drive: [`Clock::advance`] renews it.
    fn set_drive(&mut self, axis: Axis, drive: Drive) -> Result<(), DeviceError> {
        self.held[axis.index()] = None;
        let burst_s = self.cfg.burst_s;
        let d = self.send_burst(axis, &drive, burst_s)?.duration_s();
        self.held[axis.index()] = Some(Held {
            drive,
            renew_at_s: self.now_s() + 0.5 * d,
        });
        Ok(())
    }

    /// `:S` on the axis' channel (the controller ends the current period).
    fn stop(&mut self, axis: Axis) -> Result<(), DeviceError> {
        self.held[axis.index()] = None;
        let channel = self
            .channel_of(axis)
            .inspect_err(|_| self.stop_every_channel_quietly())?
            .channel;
        self.command(&Command::Stop { channel })?;
        self.end_within_a_period(axis);
        Ok(())
    }

    /// What the driver commanded: the held drive, and the drive of the last burst until the
    /// driver expects it to end (no controller query: see [`SmaractStage::controller_status`]).
    fn status(&self, axis: Axis) -> Result<AxisStatus, DeviceError> {
        self.channel_of(axis)?;
        let now = self.now_s();
        Ok(AxisStatus {
            requested: self.held[axis.index()].map(|h| h.drive),
            active: self.sent[axis.index()]
                .filter(|s| s.end_s > now)
                .map(|s| s.drive),
        })
    }

    fn max_frequency_hz(&self) -> f64 {
        self.cfg.max_frequency_hz
    }

    /// `:S` to every configured channel, even when one fails (reconnecting if needed).
    fn stop_all(&mut self) -> Result<(), DeviceError> {
        self.stop_every_channel()
    }
}

impl Clock for SmaractStage {
    /// Seconds since the driver connected (wall clock).
    fn now_s(&self) -> f64 {
        self.clock0.elapsed().as_secs_f64()
    }

    /// Waits in real time, renewing held drives half a burst before their burst ends.
    fn advance(&mut self, dt_s: f64) -> Result<(), DeviceError> {
        crate::device::check_dt_s(dt_s).map_err(|e| e.on_device(self.device.clone()))?;
        let target = self.now_s() + dt_s;
        loop {
            let now = self.now_s();
            for axis in Axis::ALL {
                if let Some(h) = self.held[axis.index()] {
                    if h.renew_at_s <= now {
                        Actuator::set_drive(self, axis, h.drive)?;
                    }
                }
            }
            let now = self.now_s();
            if now >= target {
                return Ok(());
            }
            let next = self
                .held
                .iter()
                .flatten()
                .map(|h| h.renew_at_s)
                .fold(target, f64::min);
            std::thread::sleep(Duration::from_secs_f64((next - now).max(0.0)));
        }
    }

    fn kind(&self) -> ClockKind {
        ClockKind::Wall
    }
}

impl Drop for SmaractStage {
    fn drop(&mut self) {
        // A driver whose first connection failed never commanded anything.
        if self.connections > 0 {
            self.stop_every_channel_quietly();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::axis::Direction;

    fn offline(cfg: SmaractConfig) -> SmaractStage {
        SmaractStage {
            device: "smaract-mcs test".into(),
            address: "127.0.0.1:1".into(),
            axes: cfg.axes.keys().copied().collect(),
            cfg,
            link: None,
            connections: 0,
            version: (0, 0, 0),
            channels: 3,
            clock0: Instant::now(),
            held: [None; 3],
            sent: [None; 3],
            unreachable: false,
        }
    }

    #[test]
    fn maps_a_f_d_th_to_one_burst() {
        let mut cfg = SmaractConfig::new("127.0.0.1:1");
        cfg.axes.get_mut(&Axis::Y).unwrap().direction_sign = -1;
        let s = offline(cfg);
        let d = Drive::new(90.0, 20.0, Direction::Forward, 1000.0).unwrap();
        let c = s.step_command(Axis::X, &d, 1.0).unwrap();
        assert_eq!(
            c,
            StepCommand {
                channel: 0,
                steps: 20,
                amplitude: 3686, // 90 V · 40.95 = 3685.5 → 3686
                frequency_hz: 20
            }
        );
        assert_eq!(c.duration_s(), 1.0);
        let back = Drive::new(50.0, 12.6, Direction::Backward, 1000.0).unwrap();
        let c = s.step_command(Axis::X, &back, 0.5).unwrap();
        assert_eq!((c.steps, c.frequency_hz, c.amplitude), (-7, 13, 2048));
        // Mounting sign −1 turns a forward drive into negative steps.
        let c = s.step_command(Axis::Y, &d, 0.25).unwrap();
        assert_eq!((c.channel, c.steps), (1, -5));
        // A very short hold is still one whole period.
        assert_eq!(s.step_command(Axis::Z, &d, 1e-4).unwrap().steps, 1);
    }

    #[test]
    fn rejects_what_the_controller_cannot_do() {
        let mut cfg = SmaractConfig::new("127.0.0.1:1");
        cfg.axes.remove(&Axis::Z);
        cfg.min_frequency_hz = 2.0;
        let s = offline(cfg);
        let hi = Drive::new(120.0, 10.0, Direction::Forward, 1000.0).unwrap();
        let e = s.step_command(Axis::X, &hi, 1.0).unwrap_err().to_string();
        assert!(
            e.contains("amplitude_v = 120 is out of range: allowed 0 to 100.000 V"),
            "{e}"
        );
        let slow = Drive::new(50.0, 1.0, Direction::Forward, 1000.0).unwrap();
        let e = s.step_command(Axis::X, &slow, 1.0).unwrap_err().to_string();
        assert!(e.contains("frequency_hz = 1"), "{e}");
        let d = Drive::new(50.0, 900.0, Direction::Forward, 1000.0).unwrap();
        let e = s.step_command(Axis::X, &d, 40.0).unwrap_err().to_string();
        assert!(e.contains("steps = 36000"), "{e}");
        let e = s.step_command(Axis::X, &d, 0.0).unwrap_err().to_string();
        assert!(e.contains("hold_s = 0"), "{e}");
        let e = s.step_command(Axis::Z, &d, 1.0).unwrap_err().to_string();
        assert!(
            e.contains("axis z has no channel (configured: x, y)"),
            "{e}"
        );
    }

    #[test]
    fn replies_must_answer_their_command() {
        let st = Command::GetStatus { channel: 1 };
        assert!(reply_fits(
            &st,
            &Reply::Status {
                channel: 1,
                code: 0
            }
        ));
        assert!(!reply_fits(
            &st,
            &Reply::Status {
                channel: 0,
                code: 0
            }
        ));
        let stop = Command::Stop { channel: 2 };
        assert!(reply_fits(
            &stop,
            &Reply::Error {
                channel: 2,
                code: 0
            }
        ));
        assert!(!reply_fits(
            &stop,
            &Reply::Error {
                channel: -1,
                code: 0
            }
        ));
        assert!(reply_fits(
            &Command::SetCommunicationMode(0),
            &Reply::Error {
                channel: -1,
                code: 0
            }
        ));
        assert!(!reply_fits(
            &Command::GetNumberOfChannels,
            &Reply::InterfaceVersion(1, 0, 0)
        ));
    }
}

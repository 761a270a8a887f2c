//! The subset of the SmarAct MCS ASCII programming interface that nanompc uses, shared by the
//! driver ([`super::smaract`]) and the emulator ([`super::emulator`]): encoding and parsing of
//! commands and replies, the error-code table and the channel status codes. Sources of every
//! detail are listed in `docs/hardware.md`.
//!
//! Invariants: a frame is `:` + command + `\n` in both directions; every command sent in
//! synchronous communication mode gets exactly one reply line; `encode` and `parse` are exact
//! inverses for every value they accept (tested below), so the emulator understands exactly what
//! the driver sends.

use std::fmt;

/// TCP port of the MCS Ethernet interface when the address names none.
pub const DEFAULT_PORT: u16 = 5000;
/// Largest step amplitude code (12 bit) of `MST`; 4095 ≙ 100 V.
pub const MAX_AMPLITUDE_CODE: u32 = 4095;
/// Sawtooth amplitude [V] at [`MAX_AMPLITUDE_CODE`] (controller output, no external amplifier).
pub const FULL_SCALE_V: f64 = 100.0;
/// Step frequency range of `MST` [Hz] (integers).
pub const MIN_FREQUENCY_HZ: u32 = 1;
pub const MAX_FREQUENCY_HZ: u32 = 18_500;
/// Largest |steps| of one `MST` burst.
pub const MAX_STEPS: i32 = 30_000;
/// Channel index the controller uses in replies to system-wide commands.
pub const SYSTEM_CHANNEL: i64 = -1;
/// Longest reply line the driver accepts [bytes] (replies of the subset are < 40 bytes).
pub const MAX_LINE_BYTES: usize = 256;

/// Error codes of `:E<channel>,<code>` replies (0 = acknowledgement).
pub const SYNTAX_ERROR: i64 = 1;
pub const INVALID_COMMAND: i64 = 2;
pub const TOO_FEW_PARAMETERS: i64 = 5;
pub const TOO_MANY_PARAMETERS: i64 = 6;
pub const INVALID_PARAMETER: i64 = 7;
pub const COMMAND_NOT_PROCESSABLE: i64 = 150;

/// Text of a controller error code (from the public drivers' tables; "unknown error" else).
pub fn error_text(code: i64) -> &'static str {
    match code {
        0 => "no error",
        1 => "syntax error",
        2 => "invalid command",
        3 => "overflow",
        4 => "parse error",
        5 => "too few parameters",
        6 => "too many parameters",
        7 => "invalid parameter",
        8 => "wrong mode",
        129 => "no sensor present",
        140 => "sensor disabled",
        141 => "command overridden",
        142 => "end stop reached",
        143 => "wrong sensor type",
        144 => "could not find reference mark",
        145 => "wrong end effector type",
        146 => "movement locked",
        147 => "range limit reached",
        148 => "physical position unknown",
        150 => "command not processable",
        151 => "waiting for trigger",
        152 => "command not triggerable",
        153 => "command queue full",
        154 => "invalid component",
        155 => "invalid sub component",
        156 => "invalid property",
        157 => "permission denied",
        159 => "power amplifier disabled",
        _ => "unknown error",
    }
}

/// Channel status codes of `:GS` (`:S<channel>,<code>`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChannelStatus {
    Stopped,
    Stepping,
    Scanning,
    Holding,
    Targeting,
    MoveDelay,
    Calibrating,
    FindingReferenceMark,
    /// Code 8: "opening" (gripper) in the MCSControl header; BLISS calls it "locked".
    Opening,
    /// Code 9: emergency stop, further movement refused (EPICS, ALBA).
    Locked,
    Unknown(i64),
}

impl ChannelStatus {
    /// At rest: stopped (0) or holding (3). Every other code, known or not, counts as motion
    /// (conservative).
    pub fn is_idle(self) -> bool {
        matches!(self, ChannelStatus::Stopped | ChannelStatus::Holding)
    }
    pub fn from_code(code: i64) -> ChannelStatus {
        match code {
            0 => ChannelStatus::Stopped,
            1 => ChannelStatus::Stepping,
            2 => ChannelStatus::Scanning,
            3 => ChannelStatus::Holding,
            4 => ChannelStatus::Targeting,
            5 => ChannelStatus::MoveDelay,
            6 => ChannelStatus::Calibrating,
            7 => ChannelStatus::FindingReferenceMark,
            8 => ChannelStatus::Opening,
            9 => ChannelStatus::Locked,
            c => ChannelStatus::Unknown(c),
        }
    }
    pub fn code(self) -> i64 {
        match self {
            ChannelStatus::Stopped => 0,
            ChannelStatus::Stepping => 1,
            ChannelStatus::Scanning => 2,
            ChannelStatus::Holding => 3,
            ChannelStatus::Targeting => 4,
            ChannelStatus::MoveDelay => 5,
            ChannelStatus::Calibrating => 6,
            ChannelStatus::FindingReferenceMark => 7,
            ChannelStatus::Opening => 8,
            ChannelStatus::Locked => 9,
            ChannelStatus::Unknown(c) => c,
        }
    }
}

/// A command of the subset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// `:SCM<mode>` — communication mode (0 = synchronous: every command is answered).
    SetCommunicationMode(u32),
    /// `:GIV` — interface version → `:IV<major>,<minor>,<update>`.
    GetInterfaceVersion,
    /// `:GNC` — number of channels → `:N<n>`.
    GetNumberOfChannels,
    /// `:MST<ch>,<steps>,<amplitude>,<frequency>` — open-loop burst of |steps| sawtooth steps
    /// (sign = direction) → `:E<ch>,0`.
    MoveStep {
        channel: u32,
        steps: i32,
        amplitude: u32,
        frequency_hz: u32,
    },
    /// `:S<ch>` — stop the channel → `:E<ch>,0`.
    Stop { channel: u32 },
    /// `:GS<ch>` — channel status → `:S<ch>,<code>`.
    GetStatus { channel: u32 },
}

impl Command {
    /// The frame sent on the wire, newline included.
    pub fn encode(&self) -> String {
        match *self {
            Command::SetCommunicationMode(m) => format!(":SCM{m}\n"),
            Command::GetInterfaceVersion => ":GIV\n".into(),
            Command::GetNumberOfChannels => ":GNC\n".into(),
            Command::MoveStep {
                channel,
                steps,
                amplitude,
                frequency_hz,
            } => format!(":MST{channel},{steps},{amplitude},{frequency_hz}\n"),
            Command::Stop { channel } => format!(":S{channel}\n"),
            Command::GetStatus { channel } => format!(":GS{channel}\n"),
        }
    }

    /// The channel a reply to this command names (`-1` for system commands).
    pub fn reply_channel(&self) -> i64 {
        match *self {
            Command::MoveStep { channel, .. }
            | Command::Stop { channel }
            | Command::GetStatus { channel } => channel as i64,
            _ => SYSTEM_CHANNEL,
        }
    }

    /// Parses one received line (without the newline), as a controller does. The error is the
    /// reply the controller sends: `(channel, code)`.
    pub fn parse(line: &str) -> Result<Command, (i64, i64)> {
        let body = line
            .trim_end_matches('\r')
            .strip_prefix(':')
            .ok_or((SYSTEM_CHANNEL, SYNTAX_ERROR))?;
        let name_len = body
            .find(|c: char| !c.is_ascii_uppercase())
            .unwrap_or(body.len());
        let (name, args) = body.split_at(name_len);
        let nums = |n: usize| -> Result<Vec<i64>, (i64, i64)> {
            if args.is_empty() {
                return if n == 0 {
                    Ok(vec![])
                } else {
                    Err((SYSTEM_CHANNEL, TOO_FEW_PARAMETERS))
                };
            }
            let v: Vec<i64> = args
                .split(',')
                .map(|s| s.trim().parse::<i64>())
                .collect::<Result<_, _>>()
                .map_err(|_| (SYSTEM_CHANNEL, SYNTAX_ERROR))?;
            let ch = v[0];
            match v.len().cmp(&n) {
                std::cmp::Ordering::Less => Err((ch, TOO_FEW_PARAMETERS)),
                std::cmp::Ordering::Greater => Err((ch, TOO_MANY_PARAMETERS)),
                std::cmp::Ordering::Equal => Ok(v),
            }
        };
        let channel = |v: i64| -> Result<u32, (i64, i64)> {
            u32::try_from(v).map_err(|_| (v, INVALID_PARAMETER))
        };
        match name {
            "SCM" => {
                let v = nums(1)?;
                let m = u32::try_from(v[0]).map_err(|_| (SYSTEM_CHANNEL, INVALID_PARAMETER))?;
                Ok(Command::SetCommunicationMode(m))
            }
            "GIV" => nums(0).map(|_| Command::GetInterfaceVersion),
            "GNC" => nums(0).map(|_| Command::GetNumberOfChannels),
            "MST" => {
                let v = nums(4)?;
                let ch = v[0];
                let bad = (ch, INVALID_PARAMETER);
                Ok(Command::MoveStep {
                    channel: channel(ch)?,
                    steps: i32::try_from(v[1]).map_err(|_| bad)?,
                    amplitude: u32::try_from(v[2]).map_err(|_| bad)?,
                    frequency_hz: u32::try_from(v[3]).map_err(|_| bad)?,
                })
            }
            "S" => Ok(Command::Stop {
                channel: channel(nums(1)?[0])?,
            }),
            "GS" => Ok(Command::GetStatus {
                channel: channel(nums(1)?[0])?,
            }),
            _ => Err((SYSTEM_CHANNEL, INVALID_COMMAND)),
        }
    }
}

impl fmt::Display for Command {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.encode().trim_end())
    }
}

/// A reply of the subset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reply {
    /// `:E<ch>,<code>`: code 0 acknowledges, anything else is an error.
    Error { channel: i64, code: i64 },
    /// `:N<n>`.
    NumberOfChannels(u32),
    /// `:IV<major>,<minor>,<update>`.
    InterfaceVersion(u32, u32, u32),
    /// `:S<ch>,<code>`.
    Status { channel: i64, code: i64 },
}

impl Reply {
    pub fn encode(&self) -> String {
        match *self {
            Reply::Error { channel, code } => format!(":E{channel},{code}\n"),
            Reply::NumberOfChannels(n) => format!(":N{n}\n"),
            Reply::InterfaceVersion(a, b, c) => format!(":IV{a},{b},{c}\n"),
            Reply::Status { channel, code } => format!(":S{channel},{code}\n"),
        }
    }

    /// Parses a reply line (without the newline); the error says what is wrong.
    pub fn parse(line: &str) -> Result<Reply, String> {
        let body = line
            .trim_end_matches('\r')
            .strip_prefix(':')
            .ok_or_else(|| "a reply must start with `:`".to_string())?;
        let name_len = body
            .find(|c: char| !c.is_ascii_uppercase())
            .unwrap_or(body.len());
        let (name, args) = body.split_at(name_len);
        let v: Vec<i64> = args
            .split(',')
            .map(|s| s.parse::<i64>())
            .collect::<Result<_, _>>()
            .map_err(|_| format!("`{args}` is not a comma-separated list of integers"))?;
        let count = |n: usize| -> Result<(), String> {
            if v.len() == n {
                Ok(())
            } else {
                Err(format!("`{name}` carries {} values, expected {n}", v.len()))
            }
        };
        let unsigned =
            |x: i64| u32::try_from(x).map_err(|_| format!("{x} is not a non-negative count"));
        match name {
            "E" => count(2).map(|_| Reply::Error {
                channel: v[0],
                code: v[1],
            }),
            "N" => {
                count(1)?;
                Ok(Reply::NumberOfChannels(unsigned(v[0])?))
            }
            "IV" => {
                count(3)?;
                Ok(Reply::InterfaceVersion(
                    unsigned(v[0])?,
                    unsigned(v[1])?,
                    unsigned(v[2])?,
                ))
            }
            "S" => count(2).map(|_| Reply::Status {
                channel: v[0],
                code: v[1],
            }),
            _ => Err(format!("unknown reply `{name}`")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_round_trip() {
        let all = [
            Command::SetCommunicationMode(0),
            Command::GetInterfaceVersion,
            Command::GetNumberOfChannels,
            Command::MoveStep {
                channel: 2,
                steps: -30000,
                amplitude: 4095,
                frequency_hz: 18500,
            },
            Command::Stop { channel: 1 },
            Command::GetStatus { channel: 0 },
        ];
        for c in all {
            let wire = c.encode();
            assert!(wire.starts_with(':') && wire.ends_with('\n'), "{wire:?}");
            assert_eq!(Command::parse(wire.trim_end()), Ok(c), "{wire:?}");
        }
        assert_eq!(
            Command::MoveStep {
                channel: 0,
                steps: 20,
                amplitude: 3686,
                frequency_hz: 20
            }
            .encode(),
            ":MST0,20,3686,20\n"
        );
    }

    #[test]
    fn malformed_commands_get_the_controller_error_codes() {
        assert_eq!(Command::parse("MST0,1,2,3"), Err((-1, SYNTAX_ERROR)));
        assert_eq!(Command::parse(":XYZ0"), Err((-1, INVALID_COMMAND)));
        assert_eq!(Command::parse(":MST0,1,2"), Err((0, TOO_FEW_PARAMETERS)));
        assert_eq!(
            Command::parse(":MST1,1,2,3,4"),
            Err((1, TOO_MANY_PARAMETERS))
        );
        assert_eq!(Command::parse(":S"), Err((-1, TOO_FEW_PARAMETERS)));
        assert_eq!(Command::parse(":GNC5"), Err((5, TOO_MANY_PARAMETERS)));
        assert_eq!(Command::parse(":MST0,1,-2,3"), Err((0, INVALID_PARAMETER)));
        assert_eq!(Command::parse(":GS-1"), Err((-1, INVALID_PARAMETER)));
        assert_eq!(Command::parse(":MST0,a,2,3"), Err((-1, SYNTAX_ERROR)));
    }

    #[test]
    fn replies_round_trip_and_reject_garbage() {
        for r in [
            Reply::Error {
                channel: -1,
                code: 0,
            },
            Reply::Error {
                channel: 2,
                code: 150,
            },
            Reply::NumberOfChannels(3),
            Reply::InterfaceVersion(1, 3, 10),
            Reply::Status {
                channel: 1,
                code: 1,
            },
        ] {
            assert_eq!(Reply::parse(r.encode().trim_end()), Ok(r));
        }
        assert!(Reply::parse("E0,0").unwrap_err().contains("start with"));
        assert!(Reply::parse(":E0").unwrap_err().contains("expected 2"));
        assert!(Reply::parse(":Q1,2").unwrap_err().contains("unknown reply"));
        assert!(Reply::parse(":N-3").is_err());
        assert!(Reply::parse(":S0,x").is_err());
    }

    #[test]
    fn status_codes_and_error_texts() {
        for c in 0..=10 {
            assert_eq!(ChannelStatus::from_code(c).code(), c);
        }
        assert_eq!(ChannelStatus::from_code(9), ChannelStatus::Locked);
        assert_eq!(error_text(150), "command not processable");
        assert_eq!(error_text(7), "invalid parameter");
        assert_eq!(error_text(12345), "unknown error");
    }
}

//! Choosing a backend is configuration: a [`BusSpec`] parsed from a string, then [`BusSpec::open`].

use std::fmt;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::str::FromStr;

use super::{inproc::InprocBus, socketcan_bus::SocketCanBus, udp::UdpBus, Bus, CanError};

/// python-can's `UdpMulticastBus.DEFAULT_GROUP_IPv4` and default port.
pub const DEFAULT_UDP_GROUP: SocketAddr =
    SocketAddr::new(IpAddr::V4(Ipv4Addr::new(239, 74, 163, 2)), 43113);

/// Which CAN bus to use.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum BusSpec {
    /// A SocketCAN interface: `can0`, `vcan0`, any interface name.
    SocketCan { interface: String },
    /// The in-process bus of this name (`inproc` alone is `inproc:default`).
    Inproc { name: String },
    /// python-can compatible UDP multicast (`udp://239.74.163.2:43113`, `udp://[ff15::1]:43113`).
    Udp { group: SocketAddr },
}

impl BusSpec {
    /// Open an endpoint on this bus. Errors name the interface or group and say what to do.
    pub fn open(&self) -> Result<Box<dyn Bus>, CanError> {
        Ok(match self {
            BusSpec::SocketCan { interface } => Box::new(SocketCanBus::open(interface)?),
            BusSpec::Inproc { name } => Box::new(InprocBus::join(name)),
            BusSpec::Udp { group } => Box::new(UdpBus::open(*group)?),
        })
    }
}

impl fmt::Display for BusSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BusSpec::SocketCan { interface } => f.write_str(interface),
            BusSpec::Inproc { name } => write!(f, "inproc:{name}"),
            BusSpec::Udp { group } => write!(f, "udp://{group}"),
        }
    }
}

impl FromStr for BusSpec {
    type Err = CanError;

    fn from_str(text: &str) -> Result<BusSpec, CanError> {
        let invalid = |reason| CanError::InvalidSpec {
            spec: text.to_owned(),
            reason,
        };
        if text == "inproc" {
            return Ok(BusSpec::Inproc {
                name: "default".into(),
            });
        }
        if let Some(name) = text.strip_prefix("inproc:") {
            if name.is_empty() || name.chars().any(char::is_whitespace) {
                return Err(invalid(
                    "the in-process bus name after 'inproc:' must be non-empty without spaces",
                ));
            }
            return Ok(BusSpec::Inproc { name: name.into() });
        }
        if text == "udp" || text == "udp://" {
            return Ok(BusSpec::Udp {
                group: DEFAULT_UDP_GROUP,
            });
        }
        if let Some(addr) = text.strip_prefix("udp://") {
            let group = match addr.parse::<SocketAddr>() {
                Ok(sa) => sa,
                Err(_) => {
                    // A bare address takes python-can's default port.
                    let host = addr.trim_start_matches('[').trim_end_matches(']');
                    let ip: IpAddr = host
                        .parse()
                        .map_err(|_| invalid("after udp:// give a multicast IP address and optional port, e.g. udp://239.74.163.2:43113"))?;
                    SocketAddr::new(ip, DEFAULT_UDP_GROUP.port())
                }
            };
            if !group.ip().is_multicast() {
                return Err(invalid(
                    "the UDP address must be a multicast group (224.0.0.0/4 or ff00::/8)",
                ));
            }
            if group.port() == 0 {
                return Err(invalid("the UDP port must not be 0"));
            }
            return Ok(BusSpec::Udp { group });
        }
        if text.contains("://") {
            return Err(invalid("unknown scheme (only udp:// is supported)"));
        }
        // Linux interface names: 1-15 bytes, no '/', ':' or whitespace.
        if text.is_empty()
            || text.len() > 15
            || text
                .chars()
                .any(|c| c == '/' || c == ':' || c.is_whitespace() || c.is_control())
            || text == "."
            || text == ".."
        {
            return Err(invalid(
                "not a valid interface name (1-15 characters, no '/', ':' or spaces)",
            ));
        }
        Ok(BusSpec::SocketCan {
            interface: text.into(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> BusSpec {
        s.parse().unwrap_or_else(|e| panic!("{s}: {e}"))
    }

    #[test]
    fn parses_every_backend() {
        assert_eq!(
            parse("can0"),
            BusSpec::SocketCan {
                interface: "can0".into()
            }
        );
        assert_eq!(
            parse("vcan0"),
            BusSpec::SocketCan {
                interface: "vcan0".into()
            }
        );
        assert_eq!(
            parse("slcan-bench1"),
            BusSpec::SocketCan {
                interface: "slcan-bench1".into()
            }
        );
        assert_eq!(
            parse("inproc"),
            BusSpec::Inproc {
                name: "default".into()
            }
        );
        assert_eq!(parse("inproc:sim"), BusSpec::Inproc { name: "sim".into() });
        assert_eq!(
            parse("udp://239.74.163.2:43113"),
            BusSpec::Udp {
                group: DEFAULT_UDP_GROUP
            }
        );
        assert_eq!(
            parse("udp://239.74.163.2"),
            BusSpec::Udp {
                group: DEFAULT_UDP_GROUP
            }
        );
        assert_eq!(
            parse("udp"),
            BusSpec::Udp {
                group: DEFAULT_UDP_GROUP
            }
        );
        assert_eq!(
            parse("udp://[ff15::1]:5000"),
            BusSpec::Udp {
                group: "[ff15::1]:5000".parse().unwrap()
            }
        );
    }

    #[test]
    fn display_round_trips() {
        for s in [
            "can0",
            "inproc:sim",
            "udp://239.74.163.2:43113",
            "udp://[ff15::1]:5000",
        ] {
            assert_eq!(parse(s).to_string(), s);
            assert_eq!(parse(&parse(s).to_string()), parse(s));
        }
    }

    #[test]
    fn rejects_bad_specs_with_reason() {
        for bad in [
            "",
            "inproc:",
            "udp://10.0.0.1:43113",
            "udp://239.74.163.2:0",
            "udp://nonsense",
            "tcp://1.2.3.4:5",
            "a/b",
            "averyveryverylongname",
        ] {
            let err = bad.parse::<BusSpec>().unwrap_err();
            assert!(matches!(err, CanError::InvalidSpec { .. }), "{bad}: {err}");
            assert!(err.to_string().contains(&format!("{bad:?}")), "{err}");
        }
    }
}

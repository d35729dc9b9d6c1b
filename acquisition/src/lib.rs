//! Acquisition: recording xSlider sessions from an MQTT broker into the raw recording format,
//! and replaying recorded or simulated sessions into a broker as the sensors would publish them.
//! The wire format (the payload a sensor publishes) is specified in
//! `docs/recording-format.md`; [`wire`] implements it.
//!
//! Architecture invariant: knows the recording format and MQTT, nothing of stages or the store.

pub mod record;
pub mod replay;
pub mod summary;
pub mod wire;

use std::path::PathBuf;

/// Everything that can go wrong in acquisition, with the broker or file at fault.
#[derive(Debug, thiserror::Error)]
pub enum AcquisitionError {
    #[error("broker {broker}: {message}")]
    Broker { broker: String, message: String },
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error(transparent)]
    Recording(#[from] xslider_recording::RecordingError),
    #[error("{0}")]
    Usage(String),
}

/// Where the broker is, parsed from `mqtt://HOST:PORT` (1883 by default) or `mqtts://HOST:PORT`
/// (8883, TLS).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Broker {
    pub host: String,
    pub port: u16,
    pub tls: bool,
}

impl Broker {
    pub fn parse(text: &str) -> Result<Broker, AcquisitionError> {
        let (tls, rest) = if let Some(rest) = text.strip_prefix("mqtt://") {
            (false, rest)
        } else if let Some(rest) = text.strip_prefix("mqtts://") {
            (true, rest)
        } else {
            return Err(AcquisitionError::Usage(format!(
                "broker {text:?}: expected mqtt://HOST:PORT or mqtts://HOST:PORT"
            )));
        };
        let rest = rest.trim_end_matches('/');
        let (host, port) = match rest.rsplit_once(':') {
            Some((host, port)) => (
                host,
                port.parse().map_err(|_| {
                    AcquisitionError::Usage(format!(
                        "broker {text:?}: port {port:?} is not a number"
                    ))
                })?,
            ),
            None => (rest, if tls { 8883 } else { 1883 }),
        };
        if rest.contains('@') {
            // Not echoed: the text holds a password.
            return Err(AcquisitionError::Usage(
                "the broker's address holds credentials: give them as --username and XSLIDER_MQTT_PASSWORD".into(),
            ));
        }
        if host.is_empty() {
            return Err(AcquisitionError::Usage(format!(
                "broker {text:?}: expected a host"
            )));
        }
        Ok(Broker {
            host: host.to_owned(),
            port,
            tls,
        })
    }
}

impl std::fmt::Display for Broker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let scheme = if self.tls { "mqtts" } else { "mqtt" };
        write!(f, "{scheme}://{}:{}", self.host, self.port)
    }
}

/// How to authenticate to a broker. The password never reaches a file or a log.
#[derive(Clone, Default)]
pub struct Credentials {
    pub username: Option<String>,
    pub password: Option<String>,
    /// PEM file of the certificate authority that signed the broker's certificate.
    pub ca_file: Option<PathBuf>,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Credentials")
            .field("username", &self.username)
            .field("password", &self.password.as_ref().map(|_| "***"))
            .field("ca_file", &self.ca_file)
            .finish()
    }
}

/// The MQTT options both directions share: keep-alive, credentials, TLS.
pub(crate) fn mqtt_options(
    client_id: &str,
    broker: &Broker,
    credentials: &Credentials,
) -> Result<rumqttc::MqttOptions, AcquisitionError> {
    let mut options = rumqttc::MqttOptions::new(client_id, &broker.host, broker.port);
    options.set_keep_alive(std::time::Duration::from_secs(5));
    options.set_max_packet_size(1 << 20, 1 << 20);
    if let Some(user) = &credentials.username {
        options.set_credentials(user, credentials.password.clone().unwrap_or_default());
    }
    if broker.tls || credentials.ca_file.is_some() {
        let Some(ca_file) = &credentials.ca_file else {
            return Err(AcquisitionError::Usage(format!(
                "broker {broker}: TLS needs the certificate authority that signed the broker's certificate (--ca-file PEM)"
            )));
        };
        let ca = std::fs::read(ca_file).map_err(|e| AcquisitionError::File {
            path: ca_file.clone(),
            message: format!("reading the CA certificate: {e}"),
        })?;
        // One process-wide provider; a second install (another client) is a no-op. ring,
        // though rustls now marks it as lacking post-quantum key exchange (which mosquitto does
        // not offer either): aws-lc, the alternative, does not build from the registries alone
        // everywhere this does.
        #[allow(deprecated)]
        let _ = rustls::crypto::ring::default_provider().install_default();
        options.set_transport(rumqttc::Transport::Tls(rumqttc::TlsConfiguration::Simple {
            ca,
            alpn: None,
            client_auth: None,
        }));
    }
    Ok(options)
}

/// A task that ends when its handle goes, on every way out of the function that spawned it (an
/// MQTT event loop must not go on polling the broker after its client is done).
pub(crate) struct AbortOnDrop<T>(pub tokio::task::JoinHandle<T>);

impl<T> Drop for AbortOnDrop<T> {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Nanoseconds since the Unix epoch on this machine's clock.
pub(crate) fn now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broker_addresses_parse_and_refuse_credentials_in_the_url() {
        assert_eq!(
            Broker::parse("mqtt://localhost:1884").unwrap(),
            Broker {
                host: "localhost".into(),
                port: 1884,
                tls: false
            }
        );
        assert_eq!(Broker::parse("mqtts://b.lab").unwrap().port, 8883);
        assert!(Broker::parse("http://x").is_err());
        let error = Broker::parse("mqtt://u:secret@h:1")
            .unwrap_err()
            .to_string();
        assert!(
            !error.contains("secret") && error.contains("--username"),
            "{error}"
        );
        let shown = format!(
            "{:?}",
            Credentials {
                username: Some("u".into()),
                password: Some("secret".into()),
                ca_file: None
            }
        );
        assert!(!shown.contains("secret"), "{shown}");
    }
}

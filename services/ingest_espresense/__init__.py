"""cofuse ingest-espresense service: an MQTT bridge from ESPresense BLE scanners."""

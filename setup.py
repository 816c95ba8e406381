"""The repository keeps the common library in shared/ and one package per service in services/;
both install under the single import name `cofuse` (cofuse.shared, cofuse.services). setuptools'
declarative `packages.find` cannot add that prefix, so the packages are found here."""

from setuptools import find_packages, setup

setup(package_dir={"cofuse": "."},
      packages=["cofuse." + name
                for name in find_packages(include=["shared", "shared.*", "services", "services.*"])])

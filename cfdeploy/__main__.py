from cfdeploy.cli.app import entry

entry()
